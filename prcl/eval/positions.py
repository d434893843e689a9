"""Where the images were taken: positions files read as UTM metres. A CSV with a header
(``easting,northing`` in metres, or ``lat,lon`` in degrees, projected to UTM with Kruger's
transverse Mercator series), or image names in the ``@UTM_east@UTM_north@...`` form (a text
file of names, or a CSV with a name column); a database / query pair is read in one
projection (:func:`read_position_pair`)."""
from __future__ import annotations

import csv
import io as _stdio
import math
import re
from dataclasses import dataclass

import numpy as np

from .. import io
from ..errors import InputError

# ------------------------------------------------------------------------------ UTM

#: WGS84: semi-major axis (m) and flattening.
WGS84 = (6378137.0, 1.0 / 298.257223563)
UTM_K0 = 0.9996
UTM_FALSE_EASTING = 500000.0
UTM_FALSE_NORTHING_SOUTH = 10000000.0


def _kruger_alpha(n: float):
    """Kruger's series coefficients alpha_1..alpha_6 of the forward projection (Karney 2011,
    'Transverse Mercator with an accuracy of a few nanometers', eq. 35), to order n^6."""
    n2, n3, n4, n5, n6 = n ** 2, n ** 3, n ** 4, n ** 5, n ** 6
    return (
        n / 2 - 2 * n2 / 3 + 5 * n3 / 16 + 41 * n4 / 180 - 127 * n5 / 288 + 7891 * n6 / 37800,
        13 * n2 / 48 - 3 * n3 / 5 + 557 * n4 / 1440 + 281 * n5 / 630 - 1983433 * n6 / 1935360,
        61 * n3 / 240 - 103 * n4 / 140 + 15061 * n5 / 26880 + 167603 * n6 / 181440,
        49561 * n4 / 161280 - 179 * n5 / 168 + 6601661 * n6 / 7257600,
        34729 * n5 / 80640 - 3418889 * n6 / 1995840,
        212378941 * n6 / 319334400,
    )


def transverse_mercator(lat, lon, lon0, k0=UTM_K0, ellipsoid=WGS84):
    """(x, y) in metres of the ellipsoidal transverse Mercator projection (Kruger's n-series,
    accurate to well under a millimetre within thousands of km of the central meridian lon0);
    lat, lon, lon0 in degrees; x = 0 on the central meridian, y = 0 on the equator."""
    a, f = ellipsoid
    n = f / (2.0 - f)
    e = 2.0 * math.sqrt(n) / (1.0 + n)                   # first eccentricity
    A = a / (1.0 + n) * (1.0 + n ** 2 / 4 + n ** 4 / 64 + n ** 6 / 256)   # rectifying radius
    phi = np.radians(np.asarray(lat, dtype=np.float64))
    dlam = np.radians(np.asarray(lon, dtype=np.float64) - lon0)
    s = np.sin(phi)
    t = np.sinh(np.arctanh(s) - e * np.arctanh(e * s))  # tan of the conformal latitude
    xi = np.arctan2(t, np.cos(dlam))
    eta = np.arctanh(np.sin(dlam) / np.sqrt(1.0 + t * t))
    x, y = eta.copy(), xi.copy()
    for j, alpha in enumerate(_kruger_alpha(n), start=1):
        x += alpha * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
        y += alpha * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
    return k0 * A * x, k0 * A * y


def utm_zone(lat: float, lon: float) -> int:
    """The UTM zone (1-60) of a point, with the Norway (32V) and Svalbard (31X-37X) exceptions."""
    lon = ((lon + 180.0) % 360.0) - 180.0
    zone = int(math.floor((lon + 180.0) / 6.0)) + 1
    zone = min(max(zone, 1), 60)
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        return 32
    if 72.0 <= lat <= 84.0 and lon >= 0.0:
        for lo, hi, z in ((0, 9, 31), (9, 21, 33), (21, 33, 35), (33, 42, 37)):
            if lo <= lon < hi:
                return z
    return zone


def parse_zone(zone):
    """(zone number, south or None) of a zone given as 33, '33', '33N' or '33S'."""
    if zone is None:
        return None, None
    if isinstance(zone, (int, np.integer)) and not isinstance(zone, bool):
        number, south = int(zone), None
    else:
        m = re.fullmatch(r"\s*(\d{1,2})\s*([NnSs]?)\s*", str(zone))
        if not m:
            raise InputError(f"UTM zone must be a number 1-60, optionally with N or S (e.g. 33N), "
                             f"got {zone!r}")
        number = int(m.group(1))
        south = {"": None, "N": False, "S": True}[m.group(2).upper()]
    if not 1 <= number <= 60:
        raise InputError(f"UTM zone must be 1-60, got {number}")
    return number, south


def latlon_to_utm(lat, lon, zone=None, south=None):
    """(easting, northing, zone, south) of WGS84 latitudes / longitudes in degrees.

    Every point is projected in one zone, so distances stay continuous across a zone border:
    ``zone`` (1-60, or '33S') if given, else the zone of the first point (:func:`utm_zone`);
    the hemisphere (``south``: false northing 10,000 km) likewise from the first point's
    latitude unless given. Easting has the false easting of 500 km.
    """
    lat = np.atleast_1d(np.asarray(lat, dtype=np.float64))
    lon = np.atleast_1d(np.asarray(lon, dtype=np.float64))
    if lat.shape != lon.shape:
        raise InputError(f"lat and lon must have the same shape, got {lat.shape} and {lon.shape}")
    if lat.size == 0:
        raise InputError("no positions to convert")
    for name, v, lim in (("latitude", lat, 90.0), ("longitude", lon, 180.0)):
        if not np.isfinite(v).all():
            k = int(np.flatnonzero(~np.isfinite(v))[0])
            raise InputError(f"{name} {k} is not finite ({v.flat[k]})")
        if np.abs(v).max() > lim:
            k = int(np.argmax(np.abs(v) > lim))
            raise InputError(f"{name} {k} is {v.flat[k]:g}, outside [-{lim:g}, {lim:g}] degrees"
                             + (" (latitude and longitude swapped?)" if name == "latitude" else ""))
    number, zone_south = parse_zone(zone)
    if number is None:
        number = utm_zone(float(lat.flat[0]), float(lon.flat[0]))
    if south is None:
        south = zone_south if zone_south is not None else bool(lat.flat[0] < 0)
    lon0 = -183.0 + 6.0 * number
    x, y = transverse_mercator(lat, ((lon - lon0 + 180.0) % 360.0) - 180.0 + lon0, lon0)
    return (x + UTM_FALSE_EASTING, y + (UTM_FALSE_NORTHING_SOUTH if south else 0.0),
            number, bool(south))


# ------------------------------------------------------------------------------ positions

#: Header names of the coordinate columns (lower case), per kind.
EAST_NAMES = ("easting", "utm_east", "utm_easting", "east", "x")
NORTH_NAMES = ("northing", "utm_north", "utm_northing", "north", "y")
LAT_NAMES = ("lat", "latitude")
LON_NAMES = ("lon", "lng", "long", "longitude")
NAME_NAMES = ("name", "image", "image_name", "filename", "file", "path")


@dataclass
class Positions:
    """Positions read from a file: ``xy`` (n x 2, metres: UTM easting, northing), the image
    ``names`` where the file gives them (else None), ``kind`` ('easting,northing', 'lat,lon'
    or '@names'), the UTM ``zone`` and hemisphere (``south``) a lat/lon file was projected to,
    and the file ``path``. ``np.asarray(positions)`` is ``xy``."""
    xy: np.ndarray
    names: list | None = None
    kind: str = "easting,northing"
    zone: int | None = None
    south: bool | None = None
    path: str = ""

    def __array__(self, dtype=None, copy=None):
        return self.xy if dtype is None else self.xy.astype(dtype)

    def __len__(self):
        return len(self.xy)


def parse_at_name(name: str):
    """(east, north) of an image name in the ``@UTM_east@UTM_north@...`` form, read as
    gmberton/VPR-methods-evaluation does (the whole path split at '@': fields 1 and 2);
    InputError if the name has no such fields or they are not finite numbers."""
    parts = str(name).split("@")
    if len(parts) < 3:
        raise InputError(f"{name!r} is not an @UTM_east@UTM_north@ name")
    try:
        east, north = float(parts[1]), float(parts[2])
    except ValueError:
        raise InputError(f"{name!r} is not an @UTM_east@UTM_north@ name (fields "
                         f"{parts[1]!r}, {parts[2]!r} are not numbers)") from None
    if not (math.isfinite(east) and math.isfinite(north)):
        raise InputError(f"{name!r}: UTM coordinates must be finite, got {east}, {north}")
    return east, north


def _read_lines(path) -> list:
    try:
        with open(path, "r", encoding="utf-8-sig", newline="") as f:
            return f.read().splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot be read as text ({type(e).__name__}: {e})") from None


def _delimiter(line: str) -> str:
    return next((d for d in (",", ";", "\t") if d in line), ",")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _find(header, names):
    hits = [i for i, h in enumerate(header) if h in names]
    return hits[0] if hits else None


def _numbers(path, rows, col, header, line_numbers):
    out = np.empty(len(rows), dtype=np.float64)
    for r, (row, ln) in enumerate(zip(rows, line_numbers)):
        text = row[col].strip()
        try:
            v = float(text)
        except ValueError:
            raise InputError(f"{path}: line {ln}, column {header[col]!r}: {text!r} is not a number"
                             ) from None
        if not math.isfinite(v):
            raise InputError(f"{path}: line {ln}, column {header[col]!r}: {text} is not finite "
                             "(NaN/inf)")
        out[r] = v
    return out


def _names_positions(path, names, line_numbers):
    xy = np.empty((len(names), 2), dtype=np.float64)
    for r, (name, ln) in enumerate(zip(names, line_numbers)):
        try:
            xy[r] = parse_at_name(name)
        except InputError as e:
            raise InputError(f"{path}: line {ln}: {e}") from None
    return xy


def read_positions(path, zone=None) -> Positions:
    """Positions (UTM metres) of the images of one side, in the file's row order.

    Accepted files (text, comma / semicolon / tab separated; '#' lines and blank lines are
    skipped):

    * a CSV whose header names ``easting,northing`` (also utm_east / utm_north, east / north,
      x / y), in metres;
    * a CSV whose header names ``lat,lon`` (also latitude / longitude, lng): WGS84 degrees,
      projected to UTM by :func:`latlon_to_utm` (``zone`` as there; default the first
      point's);
    * a CSV with a name column (name, image, filename, file, path) and no coordinates, or a
      plain list of image names one per line (no header): names in the
      ``@UTM_east@UTM_north@...`` form (:func:`parse_at_name`).

    A CSV may carry a name column beside its coordinates: its values become ``names``.
    Every problem is an InputError naming the file (and line / column).
    """
    lines = _read_lines(path)
    numbered = [(i + 1, ln) for i, ln in enumerate(lines)
                if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise InputError(f"{path}: is empty (no positions)")
    first_no, first = numbered[0]
    if "@" in first:                                     # a list of @east@north@ names
        names = [ln.strip() for _, ln in numbered]
        xy = _names_positions(path, names, [n for n, _ in numbered])
        return Positions(xy, names, "@names", path=str(path))
    delim = _delimiter(first)
    parsed = list(csv.reader(_stdio.StringIO("\n".join(ln for _, ln in numbered)), delimiter=delim))
    header = [h.strip().lower() for h in parsed[0]]
    rows, line_numbers = parsed[1:], [n for n, _ in numbered[1:]]
    if all(_is_number(h) for h in header):
        raise InputError(f"{path}: no header: the first line must name the columns "
                         "(easting,northing or lat,lon, or a name column of @UTM_east@UTM_north@ "
                         "names)")
    if not rows:
        raise InputError(f"{path}: has a header but no positions")
    for row, ln in zip(rows, line_numbers):
        if len(row) != len(header):
            raise InputError(f"{path}: line {ln} has {len(row)} field{'s' if len(row) != 1 else ''}"
                             f", the header {len(header)}")
    cols = {k: _find(header, names) for k, names in
            (("east", EAST_NAMES), ("north", NORTH_NAMES), ("lat", LAT_NAMES),
             ("lon", LON_NAMES), ("name", NAME_NAMES))}
    names = [row[cols["name"]].strip() for row in rows] if cols["name"] is not None else None
    have_en = cols["east"] is not None and cols["north"] is not None
    have_ll = cols["lat"] is not None and cols["lon"] is not None
    if have_en:
        xy = np.column_stack([_numbers(path, rows, cols[k], header, line_numbers)
                              for k in ("east", "north")])
        return Positions(xy, names, "easting,northing", path=str(path))
    if have_ll:
        lat, lon = (_numbers(path, rows, cols[k], header, line_numbers) for k in ("lat", "lon"))
        try:
            east, north, number, south = latlon_to_utm(lat, lon, zone)
        except InputError as e:
            raise InputError(f"{path}: {e}") from None
        return Positions(np.column_stack([east, north]), names, "lat,lon", number, south, str(path))
    if names is not None:
        xy = _names_positions(path, names, line_numbers)
        return Positions(xy, names, "@names", path=str(path))
    raise InputError(f"{path}: no position columns: the header must name easting,northing "
                     f"(metres) or lat,lon (degrees), or a name column of @UTM_east@UTM_north@ "
                     f"names; it has {', '.join(header)}")


def read_position_pair(db_path, q_path, zone=None):
    """(db, q) Positions of two files in one projection: a lat/lon query file is projected to
    the zone of the database file (its first point's, unless ``zone`` is given); a lat/lon file
    cannot be paired with a UTM one of unknown zone unless ``zone`` is given."""
    db = read_positions(db_path, zone)
    qzone = zone
    if zone is None and db.zone is not None:
        qzone = f"{db.zone}{'S' if db.south else 'N'}"
    q = read_positions(q_path, qzone)
    if zone is None and (db.kind == "lat,lon") != (q.kind == "lat,lon"):
        ll, other = (db, q) if db.kind == "lat,lon" else (q, db)
        raise InputError(f"{ll.path} gives lat,lon and {other.path} UTM metres "
                         f"({other.kind}): give the UTM zone of the metres (e.g. --utm-zone "
                         f"{ll.zone}{'S' if ll.south else 'N'}) so both are in one projection")
    return db, q
