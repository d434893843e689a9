"""The authors' own programs as the oracle of prcl's OPR, VPR and SeqSLAM (issue 31): builds the
two C++ programs (PRBonn/online_place_recognition's cost-matrix app, PRBonn/vpr_relocalization's
dimension-hashing cost-matrix app and its hash_features) with cmake / g++ against Debian's
libopencv-dev and libyaml-cpp-dev, runs OpenSeqSLAM (Sünderhauf, snapshot
agtbaskara/openslam_openseqslam at 1ff633b) unmodified under GNU Octave, feeds them the packaged
matrices (and cases that exercise VPR's relocalization: a low h, a shuffled block of queries),
and stores the programs' own outputs -- OPR / VPR matched paths, OPR's visited nodes (read from
its cost image), VPR's hash-vote candidates (from its log), OpenSeqSLAM's per-cell trajectory
scores and its DD -- under tests/data/ with their provenance. Nothing fetched is copied into the
project: the sources are read from `fetch`ed git snapshots (``--mirror``) into a scratch folder
(``--work``).

Run (needs: apt-get install libopencv-dev libyaml-cpp-dev cmake g++ octave):
    python benchmarks/oracle_baselines.py [--mirror /work/.mirror] [--work /tmp/prcl-oracle]

Inputs are written as the programs' readers need them: their ``while (!eof)`` loops read one value
too many from a file that ends in whitespace, so no line has trailing whitespace and no file a
final newline (hash_features' own index, one trailing space per line, is rewritten so).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from prcl.io import packaged_path  # noqa: E402
from prcl.reference.icm import normalize  # noqa: E402

OPR_REPO = "PRBonn/online_place_recognition"
VPR_REPO = "PRBonn/vpr_relocalization"
SEQ_REPO = "agtbaskara/openslam_openseqslam"
SEQ_COMMIT = "1ff633b"          # Sünderhauf's 2013 code; later commits add a top-1 metric
DATASETS = ("gardenspoint_day_right__night_right", "gardenspoint_day_left__night_right",
            "gardenspoint_day_left__day_right", "nordland357_spring__winter")
OUT = ROOT / "tests" / "data" / "oracle_baselines.npz"
F, E = 5, 0.7
SHUFFLE_BLOCK = (120, 200)      # Nordland queries 120..199 in a fixed random order
SHUFFLE_SEED = 31

OPR_SOURCES = """apps/cost_matrix_based_matching/cost_matrix_based_matching.cpp
src/online_localizer/online_localizer.cpp src/online_localizer/priority_queue.cpp
src/online_localizer/path_element.cpp src/successor_manager/successor_manager.cpp
src/successor_manager/node.cpp src/database/cost_matrix_database.cpp
src/visualizer/full_matrix_visualizer.cpp src/tools/config_parser/config_parser.cpp
src/tools/timer/timer.cpp""".split()
VPR_LIB = """src/online_localizer/online_localizer.cpp src/online_localizer/path_element.cpp
src/successor_manager/successor_manager.cpp src/successor_manager/node.cpp
src/database/cost_matrix_database.cpp src/database/online_database.cpp src/database/list_dir.cpp
src/features/cnn_feature.cpp src/features/cnn_feature_mean.cpp src/features/vgg_feature.cpp
src/features/vgg_feature_mean.cpp src/features/feature_factory.cpp
src/features/feature_buffer.cpp src/relocalizers/dimensions_hashing.cpp
src/visualizer/full_matrix_visualizer.cpp src/tools/config_parser/config_parser.cpp
src/tools/timer/timer.cpp""".split()


def sh(cmd, cwd=None, log=None):
    r = subprocess.run(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if log is not None:
        Path(log).write_text(r.stdout)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed ({r.returncode}):\n{r.stdout[-3000:]}")
    return r.stdout


def git_dir(mirror: Path, repo: str) -> Path:
    d = mirror / repo.replace("/", "+") / "repo"
    if not d.is_dir():
        raise SystemExit(f"no snapshot of {repo} at {d} (fetch github:{repo} first)")
    return d


def commit_of(gd: Path, rev: str = "HEAD") -> str:
    return sh(["git", "--git-dir", str(gd), "rev-parse", rev]).strip()


def export(gd: Path, rev: str, dest: Path, paths) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    data = subprocess.run(["git", "--git-dir", str(gd), "archive", rev, *paths],
                          stdout=subprocess.PIPE, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=data, check=True)


CMAKE = """cmake_minimum_required(VERSION 3.10)
project(prcl_oracle CXX)
set(CMAKE_CXX_FLAGS "-std=c++11 -O3 -DCV_GRAY2BGR=cv::COLOR_GRAY2BGR -w")
find_package(OpenCV REQUIRED)
include_directories(src ${{OpenCV_INCLUDE_DIRS}})
add_library(oracle STATIC {lib})
{exes}
"""


def build(src: Path, lib, exes: dict) -> dict:
    """A minimal CMakeLists.txt (the needed src files only; no gtest, no Qt) and a build."""
    lines = []
    for name, main in exes.items():
        lines.append(f"add_executable({name} {main})\n"
                     f"target_link_libraries({name} oracle ${{OpenCV_LIBS}} yaml-cpp)")
    (src / "CMakeLists.txt").write_text(CMAKE.format(lib=" ".join(lib), exes="\n".join(lines)))
    b = src / "build"
    b.mkdir(exist_ok=True)
    sh(["cmake", "-DCMAKE_BUILD_TYPE=Release", ".."], cwd=b, log=b / "cmake.log")
    sh(["make", "-j2"], cwd=b, log=b / "make.log")
    return {name: b / name for name in exes}


# ------------------------------------------------------------------------------ inputs

def write_text(path: Path, lines) -> None:
    """Lines joined by newlines: no trailing whitespace, no final newline."""
    path.write_text("\n".join(line.rstrip() for line in lines).rstrip())


def write_costs(path: Path, S_hat32: np.ndarray) -> None:
    """The cost-matrix file: `N M`, then per query its M values of ŝ (the program: c = 1/ŝ)."""
    M, N = S_hat32.shape
    rows = [" ".join(repr(float(v)) for v in S_hat32[:, j]) for j in range(N)]
    write_text(path, [f"{N} {M}"] + rows)


def write_config(path: Path, **kw) -> None:
    write_text(path, [f"{k}: {v}" for k, v in kw.items()])


def write_features(folder: Path, X: np.ndarray) -> None:
    """One CnnFeature file per image: `1 1 d`, then its values (float64, exact)."""
    folder.mkdir(parents=True, exist_ok=True)
    for r in range(X.shape[0]):
        vals = " ".join(repr(float(v)) for v in np.asarray(X[r], dtype=np.float64))
        write_text(folder / f"{r:06d}.txt", [f"1 1 {X.shape[1]}", vals])


def read_path(path: Path, N: int):
    """matched_path.txt (`quId refId state` per line, best back to query 0) -> rows (-1: none),
    match (state 1 = REAL)."""
    rows = np.full(N, -1, dtype=np.int64)
    match = np.zeros(N, dtype=bool)
    for line in path.read_text().split("\n"):
        if line.strip():
            q, r, s = (int(t) for t in line.split())
            rows[q], match[q] = r, s == 1
    return rows, match


def read_png(path: Path) -> np.ndarray:
    """An 8-bit, non-interlaced RGB / grey PNG (what cv::imwrite writes) as H x W x C uint8."""
    data = path.read_bytes()
    pos, idat, hdr = 8, b"", None
    while pos < len(data):
        n = int.from_bytes(data[pos:pos + 4], "big")
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            hdr = body
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    W, H = int.from_bytes(hdr[0:4], "big"), int.from_bytes(hdr[4:8], "big")
    depth, ctype, interlace = hdr[8], hdr[9], hdr[12]
    if depth != 8 or interlace or ctype not in (0, 2):
        raise SystemExit(f"{path}: unexpected PNG format")
    C = 3 if ctype == 2 else 1
    raw = zlib.decompress(idat)
    stride = W * C
    out = np.zeros((H, stride), dtype=np.int32)
    prev = np.zeros(stride, dtype=np.int32)
    for y in range(H):
        f = raw[y * (stride + 1)]
        line = np.frombuffer(raw, np.uint8, stride, y * (stride + 1) + 1).astype(np.int32)
        cur = np.zeros(stride, dtype=np.int32)
        for x in range(stride):
            a = cur[x - C] if x >= C else 0
            b = prev[x]
            c = prev[x - C] if x >= C else 0
            if f == 0:
                p = 0
            elif f == 1:
                p = a
            elif f == 2:
                p = b
            elif f == 3:
                p = (a + b) >> 1
            else:
                pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                p = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            cur[x] = (line[x] + p) & 255
        out[y], prev = cur, cur
    return out.reshape(H, W, C).astype(np.uint8)


# ------------------------------------------------------------------------------ cases

def load(name: str) -> dict:
    with np.load(packaged_path(name)) as z:
        return {k: z[k] for k in z.files}


def s_hat32(S) -> np.ndarray:
    """ŝ = norm(S) as the program stores it (cv::Mat CV_32FC1): float32."""
    return normalize(np.asarray(S, dtype=np.float64), "S").astype(np.float32)


def shuffled(S):
    """Query order with the block SHUFFLE_BLOCK in a fixed random order."""
    rng = np.random.default_rng(SHUFFLE_SEED)
    order = np.arange(S.shape[1])
    a, b = SHUFFLE_BLOCK
    order[a:b] = a + rng.permutation(b - a)
    return order


def run_opr(exe: Path, work: Path, S32: np.ndarray, h: float):
    work.mkdir(parents=True, exist_ok=True)
    M, N = S32.shape
    write_costs(work / "costs.txt", S32)
    write_config(work / "config.yaml", costMatrix="costs.txt", querySize=N, expansionRate=E,
                 fanOut=F, nonMatchCost=h, costOutputName="costs.png")
    sh([str(exe), "config.yaml"], cwd=work, log=work / "run.log")
    rows, match = read_path(work / "matched_path.txt", N)
    img = read_png(work / "costs.png")                 # N x M, BGR
    green = (img[..., 0] == 0) & (img[..., 1] == 255) & (img[..., 2] == 0)
    path_px = np.zeros_like(green)
    path_px[np.flatnonzero(rows >= 0), rows[rows >= 0]] = True
    # path cells are drawn over the visited (green) ones: visited = green or on the path
    visited = (green | path_px).T                      # M x N
    return rows, match, visited


def run_vpr(exes: dict, work: Path, S32: np.ndarray, X_db, X_q, h: float):
    work.mkdir(parents=True, exist_ok=True)
    M, N = S32.shape
    if not (work / "index.txt").exists():
        write_features(work / "db", X_db)
        sh([str(exes["hash_features"]), str(work / "db") + "/", "index_raw.txt"], cwd=work,
           log=work / "hash.log")
        write_text(work / "index.txt", (work / "index_raw.txt").read_text().split("\n"))
    write_features(work / "qu", X_q)
    write_costs(work / "costs.txt", S32)
    write_config(work / "config.yaml", path2qu="qu/", simPlaces="none.txt", querySize=N,
                 expansionRate=E, fanOut=F, nonMatchCost=h, hashTable="index.txt",
                 costMatrix="costs.txt", bufferSize=100, costOutputName="costs.png")
    out = sh([str(exes["cost_matrix_based_matching_dh"]), "config.yaml"], cwd=work,
             log=work / "run.log")
    rows, match = read_path(work / "matched_path.txt", N)
    return rows, match, out.count("RELOCALIZATION"), read_candidates(out)


def read_candidates(log: str) -> np.ndarray:
    """The hash-vote candidates the program printed at each relocalization (getSuccessorsIfLost's
    `[INFO][Node] qu: j; ref: r; cost: c`, its only Node print): (query, row) pairs, sorted."""
    pairs = []
    for line in log.split("\n"):
        if line.startswith("[INFO][Node] qu: "):
            q, r = line[len("[INFO][Node] qu: "):].split(";")[:2]
            pairs.append((int(q), int(r.split(":")[1])))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


SEQ_DRIVER = r"""
global prcl_scores;
prcl_scores = {};
D = dlmread('D.txt');
params.savePath = '.'; params.saveSuffix = '';
params.dataset(1).saveFile = 'a'; params.dataset(2).saveFile = 'b';
params.contrastEnhanced.load = 0; params.contrastEnhanced.save = 0;
params.contrastEnhancement.R = 10;
params.matching.load = 0; params.matching.save = 0;
params.matching.ds = 10; params.matching.Rwindow = 10;
params.matching.vmin = 0.8; params.matching.vmax = 1.2;
results.D = D;
results = doContrastEnhancement(results, params);
results = doFindMatches(results, params);
fid = fopen('DD.txt', 'w'); fprintf(fid, '%s\n', class(results.DD));
fprintf(fid, [repmat('%.9g ', 1, size(results.DD, 2)) '\n'], double(results.DD)'); fclose(fid);
fid = fopen('scores.txt', 'w');
for k = 1:numel(prcl_scores)
  fprintf(fid, '%.9g ', double(prcl_scores{k})); fprintf(fid, '\n');
end
fclose(fid);
fid = fopen('matches.txt', 'w'); fprintf(fid, '%.17g %.17g\n', results.matches'); fclose(fid);
"""

# OpenSeqSLAM's findSingleMatch keeps its per-start-row scores local and passes them to
# `[min_value, min_idx] = min(score)`; this `min` (first on the path) records every such
# two-output call of one argument and answers with Octave's own min: the code runs unmodified.
SEQ_MIN = r"""function varargout = min(varargin)
  global prcl_scores;
  if nargout == 2 && nargin == 1
    prcl_scores{end + 1} = varargin{1};
  end
  varargout = cell(1, max(nargout, 1));
  [varargout{:}] = builtin('min', varargin{:});
end
"""


def run_seqslam(matlab: Path, work: Path, S: np.ndarray):
    """OpenSeqSLAM's doContrastEnhancement + doFindMatches on D = 1 - norm(S) (their M x N
    layout: database rows, query columns)."""
    work.mkdir(parents=True, exist_ok=True)
    M, N = S.shape
    D = 1.0 - normalize(np.asarray(S, dtype=np.float64), "S")
    write_text(work / "D.txt", [" ".join(repr(float(v)) for v in D[i]) for i in range(M)])
    (work / "driver.m").write_text(SEQ_DRIVER)
    (work / "min.m").write_text(SEQ_MIN)
    sh(["octave", "--no-gui", "--norc", "--quiet", "--eval",
        f"addpath('{work}'); addpath('{matlab}'); cd('{work}'); driver"], cwd=work,
       log=work / "octave.log")
    dd = (work / "DD.txt").read_text().split("\n")
    cls = dd[0].strip()
    DD = np.array([[float(t) for t in ln.split()] for ln in dd[1:] if ln.strip()])
    sc = [ln.split() for ln in (work / "scores.txt").read_text().split("\n") if ln.strip()]
    score = np.array([[float(t) for t in r] for r in sc])          # queries x (M + 1)
    half = 5
    if score.shape != (N - 2 * half, M + 1) or DD.shape != (M, N):
        raise SystemExit(f"OpenSeqSLAM: unexpected output shapes {score.shape}, {DD.shape}")
    return DD, cls, score


def write_provenance(meta: dict, path: Path, fixture: Path) -> None:
    """tests/data/oracle_baselines.md: what produced the fixture, from its recorded meta."""
    lines = [
        "# oracle_baselines.npz: the authors' programs' own outputs",
        "",
        f"Written by `benchmarks/oracle_baselines.py` (rerun it to regenerate; nothing fetched is "
        f"committed). Read by `tests/test_oracle_baselines.py`. The values are the programs' "
        f"own, never edited.",
        "",
        "| program | snapshot (fetched) | commit |", "|---|---|---|",
        f"| OPR: `run_localizer_cost_matrix_based` (apps/cost_matrix_based_matching) | "
        f"github:{OPR_REPO} | {meta['commits'][OPR_REPO]} |",
        f"| VPR: `cost_matrix_based_matching_dh`, `hash_features` | github:{VPR_REPO} | "
        f"{meta['commits'][VPR_REPO]} |",
        f"| OpenSeqSLAM: `doContrastEnhancement.m`, `doFindMatches.m` (unmodified) | "
        f"github:{SEQ_REPO} | {meta['commits'][SEQ_REPO]} |",
        "",
        f"Built with {meta['tools']['g++']}, OpenCV {meta['tools']['opencv']} (Debian "
        "libopencv-dev), libyaml-cpp-dev, cmake: only the needed src/ files, no gtest, no Qt, "
        "`-std=c++11 -O3 -DCV_GRAY2BGR=cv::COLOR_GRAY2BGR`. "
        f"OpenSeqSLAM ran under {meta['tools']['octave']}. Machine: {meta['machine']}.",
        "",
        "Inputs (no trailing whitespace, no final newline: the programs' `while (!eof)` readers "
        "otherwise read one value too many): the cost file `N M` then per query its M values of "
        "ŝ = float32(norm(S)) (the program: c = 1 / ŝ); VPR's query features one file per image "
        "(`1 1 d`, then the descriptor), its hash index from `hash_features` on the database "
        "features (trailing spaces stripped); OpenSeqSLAM's `results.D = 1 - norm(S)` (M x N, "
        f"double), R = 10, ds = 10, v = 0.8..1.2. F = {meta['F']}, e = {meta['e']}.",
        "",
        "Keys: `opr/<data>/h<h>/rows|match|visited` (matched_path.txt: row per query, -1 none; "
        "state REAL; visited = the green (expanded) and path cells of its cost image, M x N "
        "packbits), `vpr/<packaged|shuffled>/h<h>/rows|match` (Nordland357; `vpr/shuffle_order`: "
        f"queries {meta['shuffle_block'][0]}..{meta['shuffle_block'][1] - 1} in a random order, "
        f"seed {meta['shuffle_seed']}), `seqslam/<data>/score` (per scored query ds/2 .. N-1-ds/2, "
        "OpenSeqSLAM's `score` vector of findSingleMatch, M + 1 start rows, recorded by a `min` "
        "placed first on the path that hands every call on to Octave's own), `seqslam/<data>/DD` "
        "(its contrast-enhanced matrix, class as it computes: single); "
        "`seqslam/random41x29/S` (that case's input, seed 7); `meta` (JSON).",
        "",
        "| method | data | h | order | matches | visited / relocalizations |",
        "|---|---|---|---|---|---|",
    ]
    for c in meta["cases"]:
        if c["method"] == "seqslam":
            lines.append(f"| seqslam | {c['data']} | | | {c['queries']} scored queries | |")
        else:
            extra = c.get("visited", c.get("relocalizations"))
            lines.append(f"| {c['method']} | {c['data']} | {c['h']} | {c['order']} | "
                         f"{c['matches']} | {extra} |")
    lines += ["", f"Fixture size: {fixture.stat().st_size} bytes (compressed npz)."]
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mirror", default="/work/.mirror", type=Path,
                    help="folder of the fetched snapshots (owner+name/repo git dirs)")
    ap.add_argument("--work", default="/tmp/prcl-oracle", type=Path)
    ap.add_argument("--out", default=OUT, type=Path)
    a = ap.parse_args(argv)
    work = a.work
    god, gvd, gsd = (git_dir(a.mirror, r) for r in (OPR_REPO, VPR_REPO, SEQ_REPO))
    commits = {OPR_REPO: commit_of(god), VPR_REPO: commit_of(gvd),
               SEQ_REPO: commit_of(gsd, SEQ_COMMIT)}
    export(god, "HEAD", work / "opr", ["src", "apps/cost_matrix_based_matching"])
    export(gvd, "HEAD", work / "vpr", ["src", "apps/cost_matrix_based_matching",
                                       "apps/hash_features"])
    export(gsd, SEQ_COMMIT, work / "seqslam", ["matlab"])
    opr_exe = build(work / "opr", OPR_SOURCES[1:],
                    {"run_localizer_cost_matrix_based": OPR_SOURCES[0]})
    vpr_exes = build(work / "vpr", VPR_LIB, {
        "cost_matrix_based_matching_dh":
            "apps/cost_matrix_based_matching/cost_matrix_based_matching_dh.cpp",
        "hash_features": "apps/hash_features/hash_features.cpp"})

    store, cases = {}, []
    for name in DATASETS:
        d = load(name)
        S = np.asarray(d["S"], dtype=np.float64)
        S32 = s_hat32(S)
        for h in (3.7, 1.5):
            tag = f"opr/{name}/h{h}"
            rows, match, visited = run_opr(opr_exe["run_localizer_cost_matrix_based"],
                                           work / "runs" / tag, S32, h)
            store[f"{tag}/rows"], store[f"{tag}/match"] = rows, match
            store[f"{tag}/visited"] = np.packbits(visited, axis=None)
            cases.append(dict(method="opr", data=name, h=h, order="packaged",
                              matches=int(match.sum()), visited=int(visited.sum())))
            print(cases[-1], flush=True)
        DD, cls, score = run_seqslam(work / "seqslam" / "matlab", work / "runs" / f"seq/{name}", S)
        store[f"seqslam/{name}/score"] = score.astype(np.dtype(cls))
        store[f"seqslam/{name}/DD"] = DD.astype(np.dtype(cls))
        cases.append(dict(method="seqslam", data=name, dd_class=cls, queries=score.shape[0]))
        print(cases[-1], flush=True)

    d = load("nordland357_spring__winter")
    S = np.asarray(d["S"], dtype=np.float64)
    order = shuffled(S)
    store["vpr/shuffle_order"] = order
    for kind in ("packaged", "shuffled"):
        cols = order if kind == "shuffled" else np.arange(S.shape[1])
        S32 = s_hat32(S[:, cols])
        Xq = np.asarray(d["D_q"])[cols]
        for h in (3.7, 2.5, 1.5):
            tag = f"vpr/{kind}/h{h}"
            rows, match, nreloc, cands = run_vpr(vpr_exes, work / "runs" / f"vpr_{kind}" / f"h{h}",
                                                 S32, d["D_db"], Xq, h)
            store[f"{tag}/rows"], store[f"{tag}/match"] = rows, match
            store[f"{tag}/candidates"] = cands
            cases.append(dict(method="vpr", data="nordland357_spring__winter", h=h, order=kind,
                              matches=int(match.sum()), relocalizations=nreloc))
            print(cases[-1], flush=True)
    # an awkward random case for SeqSLAM's borders (M != N, primes)
    rng = np.random.default_rng(7)
    R = rng.standard_normal((41, 29))
    DD, cls, score = run_seqslam(work / "seqslam" / "matlab", work / "runs" / "seq/random", R)
    store["seqslam/random41x29/S"] = R
    store["seqslam/random41x29/score"] = score.astype(np.dtype(cls))
    store["seqslam/random41x29/DD"] = DD.astype(np.dtype(cls))
    cases.append(dict(method="seqslam", data="random41x29", dd_class=cls,
                      queries=score.shape[0]))

    a.out.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(commits=commits, cases=cases, F=F, e=E, shuffle_block=list(SHUFFLE_BLOCK),
                shuffle_seed=SHUFFLE_SEED, machine=platform.platform(),
                cpu=platform.processor() or platform.machine(),
                tools={"g++": sh(["g++", "--version"]).split("\n")[0],
                       "octave": [ln for ln in sh(["octave", "--version"]).split("\n")
                                  if "version" in ln][0],
                       "opencv": sh(["pkg-config", "--modversion", "opencv4"]).strip()})
    store["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(a.out, **store)
    write_provenance(meta, a.out.with_suffix(".md"), a.out)
    print(f"wrote {a.out} ({os.path.getsize(a.out)} bytes) and {a.out.with_suffix('.md')}")
    print(json.dumps(meta, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
