"""prcl's OPR, VPR and SeqSLAM against the authors' own programs' outputs (issue 31).

tests/data/oracle_baselines.npz holds what the programs themselves wrote, produced by
benchmarks/oracle_baselines.py (provenance: tests/data/oracle_baselines.md): for OPR
(PRBonn/online_place_recognition) and VPR (PRBonn/vpr_relocalization) the matched path
(matched_path.txt: a row and a match flag per query) and, for OPR, the visited nodes (its cost
image); for SeqSLAM (OpenSeqSLAM's doFindMatches.m under Octave) every per-start-row score of
every query and its contrast-enhanced DD. The programs read ŝ as float32 (cv::Mat CV_32FC1), so
prcl runs on float64(float32(norm(S))): the same costs 1 / ŝ in double. Checked query for query
(OPR / VPR, fast search and float64 reference; VPR's hash-vote candidates at every
relocalization, from the program's log) and cell for cell (SeqSLAM, both backends; the original
computes in single precision, hence the tolerance).
"""
import json
from pathlib import Path

import numpy as np
import pytest

from prcl import baselines
from prcl.baselines.opr import OPR
from prcl.baselines.vpr import VPR
from prcl.reference import baselines as refbase
from prcl.reference import graph as refgraph
from prcl.reference.icm import normalize

from conftest import load_dataset

FIXTURE = Path(__file__).resolve().parent / "data" / "oracle_baselines.npz"
DATASETS = ["gardenspoint_day_right__night_right", "gardenspoint_day_left__night_right",
            "gardenspoint_day_left__day_right", "nordland357_spring__winter"]
NORDLAND = "nordland357_spring__winter"


@pytest.fixture(scope="module")
def oracle():
    with np.load(FIXTURE) as z:
        out = {k: z[k] for k in z.files}
    out["meta"] = json.loads(str(out["meta"]))
    return out


def s_hat32(S):
    """ŝ as the programs hold it: float32(norm(S)), back in float64 (min 0, max 1 exactly)."""
    return normalize(np.asarray(S, dtype=np.float64), "S").astype(np.float32).astype(np.float64)


def run(search, S, X_q=None):
    for j in range(S.shape[1]):
        search.add(S[:, j]) if X_q is None else search.add(S[:, j], X_q[j])
    return search


def visited(search):
    """The nodes the fast search reached (M x N bool)."""
    V = np.zeros((search.M, search.n), dtype=bool)
    for k in search._node:
        if k >= 0:
            V[k % search.M, k // search.M] = True
    return V


def test_fixture_is_the_programs_output(oracle):
    """Provenance recorded; every case present; the fixture stays small."""
    meta = oracle["meta"]
    assert set(meta["commits"]) == {"PRBonn/online_place_recognition",
                                    "PRBonn/vpr_relocalization",
                                    "agtbaskara/openslam_openseqslam"}
    assert meta["commits"]["agtbaskara/openslam_openseqslam"].startswith("1ff633b")
    assert all(len(c) == 40 for c in meta["commits"].values())
    assert FIXTURE.stat().st_size < 3_000_000
    relocs = [c["relocalizations"] for c in meta["cases"] if c["method"] == "vpr"]
    assert len(relocs) == 6 and max(relocs) > 50       # the low-h cases exercise relocalization


@pytest.mark.parametrize("name", DATASETS)
@pytest.mark.parametrize("h", [3.7, 1.5])
def test_opr_path_and_visited_nodes_equal_the_programs(oracle, name, h):
    S = s_hat32(load_dataset(name)["S"])
    M, N = S.shape
    tag = f"opr/{name}/h{h}"
    want_rows, want_match = oracle[f"{tag}/rows"], oracle[f"{tag}/match"]
    want_visited = np.unpackbits(oracle[f"{tag}/visited"], count=M * N).reshape(M, N) == 1
    s = run(OPR(M, 5, 0.7, h, s_range=(0.0, 1.0)), S)
    rows, match = s.path()
    np.testing.assert_array_equal(rows, want_rows)
    np.testing.assert_array_equal(match, want_match)
    np.testing.assert_array_equal(visited(s), want_visited)
    R = refgraph.graph_search(S, 5, 0.7, h)
    np.testing.assert_array_equal(R.path_rows, want_rows)
    np.testing.assert_array_equal(R.path_match, want_match)


def vpr_case(oracle, kind):
    d = load_dataset(NORDLAND)
    cols = oracle["vpr/shuffle_order"] if kind == "shuffled" else np.arange(d["S"].shape[1])
    return s_hat32(d["S"][:, cols]), d["D_db"], d["D_q"][cols]


@pytest.mark.parametrize("kind", ["packaged", "shuffled"])
@pytest.mark.parametrize("h", [3.7, 2.5, 1.5])
def test_vpr_path_equals_the_programs(oracle, kind, h):
    """Query for query, with its relocalizations (one child each, SPEC 10)."""
    S, X_db, X_q = vpr_case(oracle, kind)
    tag = f"vpr/{kind}/h{h}"
    case = [c for c in oracle["meta"]["cases"]
            if c["method"] == "vpr" and c["order"] == kind and c["h"] == h][0]
    s = run(VPR(X_db, 5, 0.7, h, s_range=(0.0, 1.0)), S, X_q)
    rows, match = s.path()
    np.testing.assert_array_equal(rows, oracle[f"{tag}/rows"])
    np.testing.assert_array_equal(match, oracle[f"{tag}/match"])
    assert len(s.lost) == case["relocalizations"]
    # the hash vote: the program's candidates at each relocalization, query for query
    want = oracle[f"{tag}/candidates"]
    assert sorted(set(want[:, 0].tolist())) == s.lost
    for j in s.lost:
        np.testing.assert_array_equal(s.candidates(X_q[j], -1), want[want[:, 0] == j, 1])


def test_vpr_reference_path_equals_the_programs(oracle):
    """The float64 reference (looped hash vote, list frontier) on the case with the most
    relocalizations."""
    S, X_db, X_q = vpr_case(oracle, "shuffled")
    R = refgraph.graph_search(S, 5, 0.7, 1.5, X_db=X_db, X_q=X_q)
    np.testing.assert_array_equal(R.path_rows, oracle["vpr/shuffled/h1.5/rows"])
    np.testing.assert_array_equal(R.path_match, oracle["vpr/shuffled/h1.5/match"])


def original_matrix(score, M, N, half=5):
    """The original's scores placed as SPEC 7 says: query q + ds/2 (its q-th scored query),
    start row s reported at row s + ds/2; NaN where it reports nothing."""
    out = np.full((M, N), np.nan)
    for q in range(score.shape[0]):
        for s in range(score.shape[1]):
            if np.isfinite(score[q, s]):
                assert s + half <= M - 1                 # a finite score always has its row
                out[s + half, q + half] = score[q, s]
    return out


SEQ_CASES = DATASETS + ["random41x29"]


def seq_input(oracle, name):
    if name == "random41x29":
        return oracle["seqslam/random41x29/S"]
    return np.asarray(load_dataset(name)["S"], dtype=np.float64)


@pytest.mark.parametrize("name", SEQ_CASES)
def test_seqslam_scores_equal_openseqslam(oracle, backend, name):
    """Cell for cell: the scored cells hold -score (single-precision tolerance), the unscored
    ones (the same cells as the original's) the minimum of the scored."""
    S = seq_input(oracle, name)
    M, N = S.shape
    want = original_matrix(oracle[f"seqslam/{name}/score"].astype(np.float64), M, N)
    got = baselines.seqslam(S, backend=backend).astype(np.float64)
    scored = np.isfinite(want)
    assert scored.sum() > 0.9 * (M - 8) * (N - 10)
    ref = refbase.openseqslam_scores(refbase.contrast_enhance(S))
    np.testing.assert_array_equal(np.isfinite(ref), scored)
    scale = np.abs(want[scored]).max()
    np.testing.assert_allclose(got[scored], -want[scored], rtol=0, atol=2e-6 * scale)
    np.testing.assert_allclose(ref[scored], want[scored], rtol=0, atol=1e-6 * scale)
    np.testing.assert_array_equal(got[~scored], got[scored].min())
    # the original's match of each query (its least score) is prcl's best row where not tied
    for q in range(N - 10):
        col = want[:, q + 5]
        order = np.sort(col[np.isfinite(col)])
        if order[1] - order[0] > 1e-5 * scale:
            assert np.argmax(got[:, q + 5]) == np.nanargmin(col)


@pytest.mark.parametrize("name", SEQ_CASES)
def test_seqslam_contrast_enhancement_equals_openseqslam(oracle, name):
    """OpenSeqSLAM's DD (single precision) equals SPEC 7's step 2 in float64."""
    DD = oracle[f"seqslam/{name}/DD"].astype(np.float64)
    ours = refbase.contrast_enhance(seq_input(oracle, name))
    np.testing.assert_allclose(ours, DD, rtol=0, atol=4e-7 * np.abs(DD).max())


def test_centred_search_differs_from_the_original(oracle):
    """trajectory="centred" is prcl's variant, not the original's scores."""
    S = seq_input(oracle, NORDLAND)
    want = original_matrix(oracle[f"seqslam/{NORDLAND}/score"].astype(np.float64), *S.shape)
    got = baselines.seqslam(S, trajectory="centred", backend="numpy").astype(np.float64)
    scored = np.isfinite(want)
    assert not np.allclose(got[scored], -want[scored] / 11, atol=1e-3)


def test_online_cli_relocalizes_as_the_program(oracle, tmp_path):
    """prcl online --method vpr (the online VPR) on the shuffled Nordland case at h = 1.5: as
    many relocalizations as the authors' program made."""
    from conftest import run_cli
    from prcl import io
    S, X_db, X_q = vpr_case(oracle, "shuffled")
    p, out = tmp_path / "run.npz", tmp_path / "vpr.npz"
    np.savez(p, S=S, D_db=X_db, D_q=X_q)
    run_cli("online", p, "--method", "vpr", "--opr-h", "1.5", "--opr-range", "0", "1", "-o", out)
    case = [c for c in oracle["meta"]["cases"]
            if c["method"] == "vpr" and c["order"] == "shuffled" and c["h"] == 1.5][0]
    assert io.read_facts(out)["relocalizations"] == case["relocalizations"]
