"""prcl.eval.ground_truth: radius GT (KD-tree vs brute force), frames GT, UTM, position files."""
import sys

import numpy as np
import pytest
import scipy.sparse

import prcl
from prcl.errors import InputError
from prcl.eval import metrics
from prcl.eval.ground_truth import (DENSE_MAX_CELLS, Positions, frames_ground_truth, ground_truth,
                                    latlon_to_utm, load_ground_truth, parse_at_name, parse_zone,
                                    read_position_pair, read_positions, save_ground_truth, summary,
                                    transverse_mercator, utm_zone)


def brute(D, Q, r):
    dist = np.sqrt(((D[:, None, :] - Q[None, :, :]) ** 2).sum(-1))
    return dist <= r


# ------------------------------------------------------------------------------ radius GT


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kdtree_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    D = rng.uniform(0, 300, (157, 2))
    Q = rng.uniform(0, 300, (91, 2))
    H, S = ground_truth(D, Q, 25.0, 40.0)
    assert H.dtype == bool and H.shape == (157, 91)
    np.testing.assert_array_equal(H, brute(D, Q, 25.0))
    np.testing.assert_array_equal(S, brute(D, Q, 40.0))
    assert H.any() and (S & ~H).any()                  # the test sees both kinds of entries


def test_kdtree_sparse_equals_dense():
    rng = np.random.default_rng(5)
    D = rng.uniform(0, 500, (300, 2))
    Q = rng.uniform(0, 500, (120, 2))
    H, S = ground_truth(D, Q, 30.0, 50.0)
    Hs, Ss = ground_truth(D, Q, 30.0, 50.0, sparse=True)
    assert scipy.sparse.issparse(Hs) and scipy.sparse.issparse(Ss)
    assert Hs.dtype == bool and Hs.shape == H.shape
    np.testing.assert_array_equal(Hs.toarray(), H)
    np.testing.assert_array_equal(Ss.toarray(), S)


def test_boundary_counts():
    D = np.array([[0.0, 0.0], [25.0, 0.0], [15.0, 20.0], [25.000001, 0.0], [0.0, -25.0]])
    Q = np.array([[0.0, 0.0]])
    H, _ = ground_truth(D, Q, radius=25)
    np.testing.assert_array_equal(H[:, 0], [True, True, True, False, True])


def test_identical_points_and_zero_radius():
    D = np.array([[3.0, 4.0], [3.0, 4.0], [3.0, 4.5]])
    Q = np.array([[3.0, 4.0]])
    H, S = ground_truth(D, Q, radius=0.0, soft_radius=0.5)
    np.testing.assert_array_equal(H[:, 0], [True, True, False])
    np.testing.assert_array_equal(S[:, 0], [True, True, True])


def test_default_radius_is_25_and_no_soft():
    D = np.array([[0.0, 0.0], [24.9, 0.0], [25.1, 0.0]])
    H, S = ground_truth(D, np.zeros((1, 2)))
    assert S is None
    np.testing.assert_array_equal(H[:, 0], [True, True, False])


def test_auto_sparse_threshold(monkeypatch):
    g = sys.modules["prcl.eval.ground_truth"]      # the attribute prcl.eval.ground_truth is the function
    D = np.arange(20.0)[:, None] * [1.0, 0.0]
    monkeypatch.setattr(g, "DENSE_MAX_CELLS", 20 * 10)
    assert not scipy.sparse.issparse(g.ground_truth(D, D[:10], 1.0)[0])     # 200 cells: dense
    assert scipy.sparse.issparse(g.ground_truth(D, D[:11], 1.0)[0])         # 220: sparse
    assert DENSE_MAX_CELLS == 10 ** 8


def test_api_export_and_metrics():
    assert prcl.eval.ground_truth is ground_truth
    rng = np.random.default_rng(3)
    D = np.cumsum(rng.uniform(5, 10, (60, 1)), axis=0) * [1.0, 0.0]
    H, _ = prcl.eval.ground_truth(D, D[::2] + [0.0, 3.0], radius=12)
    S = -np.abs(D[:, None, 0] - D[None, ::2, 0])          # distance as similarity: R@1 = 1
    assert metrics.recall_at_k(S, H, 1) == 1.0


@pytest.mark.parametrize("bad, msg", [
    (np.array([[0.0, np.nan]]), "non-finite"),
    (np.array([[0.0, np.inf]]), "non-finite"),
    (np.zeros((0, 2)), "empty"),
    (np.zeros((2, 2, 2)), "n x d"),
    ([["a", "b"]], "cannot be read as numbers"),
])
def test_bad_positions(bad, msg):
    with pytest.raises(InputError, match=msg):
        ground_truth(bad, np.zeros((1, 2)))
    with pytest.raises(InputError, match=msg):
        ground_truth(np.zeros((1, 2)), bad)


def test_bad_shapes_and_radii():
    with pytest.raises(InputError, match="2 coordinates per point but q_pos 3"):
        ground_truth(np.zeros((3, 2)), np.zeros((2, 3)))
    with pytest.raises(InputError, match="soft_radius .* must be >= radius"):
        ground_truth(np.zeros((3, 2)), np.zeros((2, 2)), 25, 10)
    for r in (-1, np.nan, np.inf, "x", True):
        with pytest.raises(InputError, match="radius"):
            ground_truth(np.zeros((3, 2)), np.zeros((2, 2)), r)


# ------------------------------------------------------------------------------ frames


@pytest.mark.parametrize("K, offset", [(0, 0), (2, 0), (1, 3), (2, -2)])
def test_frames_matches_definition(K, offset):
    M, N = 13, 9
    H, S = frames_ground_truth(M, N, K, offset, soft=K + 2)
    i, j = np.mgrid[0:M, 0:N]
    np.testing.assert_array_equal(H, np.abs(i - (j + offset)) <= K)
    np.testing.assert_array_equal(S, np.abs(i - (j + offset)) <= K + 2)
    Hs, Ss = frames_ground_truth(M, N, K, offset, soft=K + 2, sparse=True)
    assert scipy.sparse.issparse(Hs)
    np.testing.assert_array_equal(Hs.toarray(), H)
    np.testing.assert_array_equal(Ss.toarray(), S)


def test_frames_offset_outside_and_packaged_gt():
    H, S = frames_ground_truth(4, 3, 0, offset=10)
    assert S is None and not H.any()
    Hs, _ = frames_ground_truth(4, 3, 0, offset=10, sparse=True)
    assert Hs.nnz == 0 and Hs.shape == (4, 3)
    H, _ = frames_ground_truth(5, 5, 0)
    np.testing.assert_array_equal(H, np.eye(5, dtype=bool))         # the packaged GThard: i == j


@pytest.mark.parametrize("args, msg", [
    ((0, 3, 1), "M must be >= 1"), ((3, 3, -1), "K must be >= 0"), ((3, 3, 1.5), "K must be an integer"),
    ((3, 3, 2, 0, 1), "soft .* must be >= K"), ((3, 3, 1, 0.5), "offset must be an integer"),
])
def test_frames_bad(args, msg):
    with pytest.raises(InputError, match=msg):
        frames_ground_truth(*args)


# ------------------------------------------------------------------------------ UTM
# Reference values: PROJ 9 (pyproj, +proj=utm +ellps=WGS84, the exact Kruger / Poder-Engsager
# series), to 1e-6 m; zones as the `utm` package (Norway / Svalbard exceptions included).
PROJ_POINTS = [
    # lat, lon, zone, south, easting, northing
    (51.2, 7.5, 32, False, 395201.31038158754, 5673135.240771767),
    (0.0, 3.0, 31, False, 500000.0, 0.0),
    (-33.8688, 151.2093, 56, True, 334368.633648097, 6250948.345385009),
    (37.7749, -122.4194, 10, False, 551130.7684812841, 4180998.8814990623),
    (60.0, 5.0, 32, False, 276979.92640100635, 6658157.202407252),          # Norway: 32V
    (78.2, 15.6, 33, False, 513696.94541704346, 8680760.053195585),         # Svalbard: 33X
    (-0.0001, -179.9, 1, True, 177163.80595674634, 9999988.932726583),
    (45.0, -3.01, 30, False, 499211.8470363932, 4982950.448860876),
    (71.0, 25.0, 35, False, 427338.6673200079, 7878596.001605914),
]


@pytest.mark.parametrize("lat, lon, zone, south, e, n", PROJ_POINTS)
def test_utm_reference_points(lat, lon, zone, south, e, n):
    east, north, z, s = latlon_to_utm(lat, lon)
    assert (z, s) == (zone, south)
    assert east[0] == pytest.approx(e, abs=1e-6)
    assert north[0] == pytest.approx(n, abs=1e-6)


def test_transverse_mercator_snyder_example():
    # Snyder, Map Projections - A Working Manual (USGS PP 1395, 1987), the worked ellipsoidal
    # transverse Mercator example: Clarke 1866 (a = 6378206.4 m, e^2 = 0.00676866),
    # lon0 = 75 W, k0 = 0.9996, point 40 30' N, 73 30' W: x = 127,106.5 m, y = 4,484,124.4 m.
    a, e2 = 6378206.4, 0.00676866
    x, y = transverse_mercator(40.5, -73.5, -75.0, 0.9996, (a, 1 - np.sqrt(1 - e2)))
    assert float(x) == pytest.approx(127106.5, abs=0.06)
    assert float(y) == pytest.approx(4484124.4, abs=0.06)


def test_utm_symmetry_and_one_zone_for_all():
    lat = np.array([10.0, 10.0, -10.0])
    lon = np.array([9.0 + 1.5, 9.0 - 1.5, 10.5])              # zone 32's central meridian is 9 E
    e, n, z, s = latlon_to_utm(lat, lon)
    assert (z, s) == (32, False)                              # the first point's zone / hemisphere
    assert e[0] - 500000 == pytest.approx(500000 - e[1], abs=1e-6)
    assert n[0] == pytest.approx(n[1], abs=1e-6)
    assert n[2] == pytest.approx(-n[0], abs=1e-6)             # north hemisphere kept: continuous
    e2, n2, z2, s2 = latlon_to_utm(lat, lon, zone="33S")
    assert (z2, s2) == (33, True) and n2[0] > 10e6
    # a kilometre of latitude is a kilometre of northing (to the scale factor, ~0.9996)
    _, nn, _, _ = latlon_to_utm([45.0, 45.0 + 1 / 111.13], [9.0, 9.0])
    assert nn[1] - nn[0] == pytest.approx(999.6, rel=2e-3)


def test_utm_zone_rules_and_parse():
    assert utm_zone(0, -180) == 1 and utm_zone(0, 179.99) == 60 and utm_zone(0, 180) == 1
    assert utm_zone(0, 3.0) == 31 and utm_zone(0, 5.99) == 31 and utm_zone(0, 6.0) == 32
    assert utm_zone(60, 4) == 32 and utm_zone(50, 4) == 31
    assert [utm_zone(80, x) for x in (5, 10, 25, 40)] == [31, 33, 35, 37]
    assert parse_zone("32n") == (32, False) and parse_zone(" 56S ") == (56, True)
    assert parse_zone(7) == (7, None) and parse_zone(None) == (None, None)
    for bad in ("0", "61", "32Q", "abc", ""):
        with pytest.raises(InputError, match="UTM zone"):
            parse_zone(bad)


@pytest.mark.parametrize("lat, lon, msg", [
    (91.0, 0.0, "latitude 0 is 91, outside .* swapped"), (0.0, 181.0, "longitude 0 is 181"),
    (np.nan, 0.0, "latitude 0 is not finite"),
])
def test_utm_bad(lat, lon, msg):
    with pytest.raises(InputError, match=msg):
        latlon_to_utm(lat, lon)


# ------------------------------------------------------------------------------ @ names


def test_parse_at_name():
    # gmberton/VPR-methods-evaluation's form: path/to/@utm_east@utm_north@...@.jpg
    name = "database/@0543256.96@4178906.24@10@S@037.75643@-122.50853@@@@@@pitch1_yaw1@.jpg"
    assert parse_at_name(name) == (543256.96, 4178906.24)
    assert parse_at_name("@1e3@-2.5@") == (1000.0, -2.5)
    for bad, msg in (("img_0001.jpg", "is not an @UTM_east@UTM_north@ name"),
                     ("@12@x@.jpg", "not numbers"), ("a@1.jpg", "is not an @"),
                     ("@nan@1@.jpg", "finite")):
        with pytest.raises(InputError, match=msg):
            parse_at_name(bad)


# ------------------------------------------------------------------------------ files


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_read_easting_northing_csv(tmp_path):
    p = write(tmp_path, "db.csv", "# a comment\nname,easting,northing\nA,10.5,20\n\nB,11,-3e2\n")
    P = read_positions(p)
    assert isinstance(P, Positions) and P.kind == "easting,northing" and P.zone is None
    np.testing.assert_array_equal(np.asarray(P), [[10.5, 20.0], [11.0, -300.0]])
    assert P.names == ["A", "B"] and len(P) == 2


@pytest.mark.parametrize("header, delim", [("Easting;Northing", ";"), ("utm_east\tutm_north", "\t"),
                                           ("x,y", ",")])
def test_read_csv_header_aliases(tmp_path, header, delim):
    p = write(tmp_path, "p.csv", f"{header}\n1{delim}2\n3{delim}4\n")
    np.testing.assert_array_equal(read_positions(p).xy, [[1, 2], [3, 4]])


def test_read_latlon_csv(tmp_path):
    rows = "\n".join(f"{lat},{lon}" for lat, lon, *_ in PROJ_POINTS[:1] + PROJ_POINTS[4:5])
    p = write(tmp_path, "ll.csv", "lat,lon\n" + rows + "\n")
    P = read_positions(p)
    assert (P.kind, P.zone, P.south) == ("lat,lon", 32, False)
    assert P.xy[0, 0] == pytest.approx(PROJ_POINTS[0][4], abs=1e-6)
    assert P.xy[1, 1] == pytest.approx(PROJ_POINTS[4][5], abs=1e-6)
    p2 = write(tmp_path, "ll2.csv", "longitude,latitude\n7.5,51.2\n")       # any column order
    assert read_positions(p2).xy[0, 1] == pytest.approx(PROJ_POINTS[0][5], abs=1e-6)


def test_read_names_list_and_name_column(tmp_path):
    names = ["db/@100.5@200@x@.jpg", "db/@101@-7.25@y@.jpg"]
    P = read_positions(write(tmp_path, "names.txt", "\n".join(names) + "\n"))
    assert P.kind == "@names" and P.names == names
    np.testing.assert_array_equal(P.xy, [[100.5, 200.0], [101.0, -7.25]])
    P2 = read_positions(write(tmp_path, "n.csv", "image,other\n" + "\n".join(f"{n},1" for n in names)))
    np.testing.assert_array_equal(P2.xy, P.xy)


def test_pair_shares_the_zone(tmp_path):
    db = write(tmp_path, "db.csv", "lat,lon\n51.2,5.999\n")            # zone 31
    q = write(tmp_path, "q.csv", "lat,lon\n51.2,6.001\n")              # zone 32 on its own
    d, qq = read_position_pair(db, q)
    assert d.zone == qq.zone == 31
    assert np.hypot(*(d.xy[0] - qq.xy[0])) == pytest.approx(139.7, abs=0.5)   # 0.002 deg at 51.2 N
    en = write(tmp_path, "en.csv", "easting,northing\n1,2\n")
    with pytest.raises(InputError, match="lat,lon and .* UTM metres .* --utm-zone 31N"):
        read_position_pair(db, en)
    assert read_position_pair(db, en, zone="31N")[1].kind == "easting,northing"


@pytest.mark.parametrize("text, msg", [
    ("", "is empty"),
    ("# only a comment\n", "is empty"),
    ("easting,northing\n", "header but no positions"),
    ("1,2\n3,4\n", "no header"),
    ("a,b\n1,2\n", "no position columns: .* it has a, b"),
    ("easting,height\n1,2\n", "no position columns"),
    ("easting,northing\n1,x\n", "line 2, column 'northing': 'x' is not a number"),
    ("easting,northing\n1,2\nnan,2\n", "line 3, column 'easting': nan is not finite"),
    ("easting,northing\n1,2,3\n", "line 2 has 3 fields, the header 2"),
    ("lat,lon\n95,2\n", "latitude 0 is 95"),
    ("name\nimg1.jpg\n", "line 2: 'img1.jpg' is not an @UTM_east@UTM_north@ name"),
    ("@1@2@.jpg\nplain.jpg\n", "line 2: 'plain.jpg' is not an @"),
])
def test_read_positions_errors_are_one_line(tmp_path, text, msg):
    p = write(tmp_path, "bad.csv", text)
    with pytest.raises(InputError, match=msg) as e:
        read_positions(p)
    assert str(e.value).startswith(str(p)) and "\n" not in str(e.value)


def test_read_positions_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_positions(tmp_path / "nope.csv")


# ------------------------------------------------------------------------------ save / load


def test_save_load_dense(tmp_path):
    H, S = frames_ground_truth(7, 5, 1, soft=2)
    p = save_ground_truth(tmp_path / "gt.npz", H, S, {"frames": 1, "radius": None})
    z = np.load(p)
    assert set(z.files) == {"GThard", "GTsoft", "frames"}                # None facts left out
    np.testing.assert_array_equal(z["GThard"], H)
    H2, S2 = prcl.io.load_ground_truth(p)
    np.testing.assert_array_equal(H2, H)
    np.testing.assert_array_equal(S2, S)
    H3, S3 = load_ground_truth(p)
    np.testing.assert_array_equal(S3, S)


def test_save_load_sparse(tmp_path):
    H, S = frames_ground_truth(40, 30, 1, offset=2, soft=3, sparse=True)
    p = save_ground_truth(tmp_path / "gt.npz", H, S)
    np.testing.assert_array_equal(scipy.sparse.load_npz(p).toarray(), H.toarray())
    H2, S2 = load_ground_truth(p)
    assert scipy.sparse.issparse(H2) and H2.dtype == bool
    np.testing.assert_array_equal(H2.toarray(), H.toarray())
    np.testing.assert_array_equal(S2.toarray(), S.toarray())
    H4, S4 = load_ground_truth(save_ground_truth(tmp_path / "h.npz", H))
    assert S4 is None and H4.nnz == H.nnz


def test_save_rejects_bad_path_and_reserved(tmp_path):
    H, _ = frames_ground_truth(3, 3, 0)
    with pytest.raises(InputError, match="unsupported output type '.npy'"):
        save_ground_truth(tmp_path / "gt.npy", H)
    with pytest.raises(InputError, match="reserved"):
        save_ground_truth(tmp_path / "gt.npz", H, None, {"GThard": 1})
    assert not list(tmp_path.iterdir())


def test_summary():
    H, S = frames_ground_truth(6, 4, 0, offset=3, soft=1)
    s = summary(H, S)
    assert s == {"M": 6, "N": 4, "hard": 3, "queries_matched": 3, "sparse": False, "soft": 9}
    Hs, Ss = frames_ground_truth(6, 4, 0, offset=3, soft=1, sparse=True)
    assert summary(Hs, Ss) == dict(s, sparse=True)
