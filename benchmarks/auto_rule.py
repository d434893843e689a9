"""Issue 26: the defaults (prcl/auto.py) against every configuration and the baselines, on
the packaged data and on generated routes (benchmarks/gen.py's four kinds), AP by SPEC 6
(SPEC 9 on candidate results).

Every prcl configuration: method mul / min, S raw / contrast-enhanced, dense / candidates
(K = 25), calibrate none / max (SPEC 11); "defaults" is prcl.optimize(S, S_db, S_q) with no
option (its choice printed); "paper" is preset="paper". Baselines as their authors publish
them: SeqSLAM (OpenSeqSLAM's trajectories, and prcl's stronger centred variant), Delta, ABLE,
OPR.

The generated routes come in two sets: the *design* set (noise 2 and 4, seeds 1-2, 400 x 300),
on which the rule was designed, and the *held-back* set (noise 3, seeds 3-4, 500 x 350), run
only after the rule was fixed. ``--large`` adds two routes at 4200 x 4000, where the
defaults pick candidates (dense configurations are not run there: too slow for this table).

    python benchmarks/auto_rule.py                 # everything (about 3-5 minutes on 2 cores)
    python benchmarks/auto_rule.py --sets packaged
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import gen  # noqa: E402
from common import load, machine_line  # noqa: E402

import prcl  # noqa: E402
from prcl import baselines  # noqa: E402
from prcl.calibrate import calibrate_result  # noqa: E402
from prcl.eval import metrics  # noqa: E402

DATA = Path(prcl.__file__).resolve().parent / "data"
BASELINES = ("seqslam", "seqslam/centred", "delta", "able", "opr")
SETS = ("packaged", "design", "heldback", "large")


def short(name):
    return (name.replace("gardenspoint_", "GP ").replace("nordland357_", "Nordland357 ")
            .replace("__", " / ").replace("_", "-").replace(".npz", ""))


def datasets(which):
    if "packaged" in which:
        for p in sorted(DATA.glob("*.npz")):
            z = np.load(p)
            yield "packaged", short(p.name), z["S"], z["S_db"], z["S_q"], z["GThard"], z["GTsoft"]
    for group, shape, noises, seeds in (("design", (400, 300), (2.0, 4.0), (1, 2)),
                                        ("heldback", (500, 350), (3.0,), (3, 4)),
                                        ("large", (4200, 4000), (3.0,), (5,))):
        if group not in which:
            continue
        kinds = ("shift", "daynight") if group == "large" else gen.KINDS
        for kind in kinds:
            for nz in noises:
                for seed in seeds:
                    S, S_db, S_q, hard, soft = gen.route_inputs(*shape, kind, seed, nz)
                    yield group, f"{kind} n{nz:g} s{seed}", S, S_db, S_q, hard, soft


def configurations(large):
    for method in ("mul", "min"):
        for enhance in (None, "contrast"):
            for cand in ((25,) if large else (None, 25)):
                yield method, enhance, cand


def config_name(method, enhance, cand, cal):
    return (f"{method}{'+contrast' if enhance else ''}{'/cand' if cand else ''}"
            f"{'/cal' if cal == 'max' else ''}")


def run(S, S_db, S_q, hard, soft, large):
    def ap(X):
        return metrics.average_precision(X.S if hasattr(X, "S") else X, hard, soft)
    row = {}
    for method, enhance, cand in configurations(large):
        r = prcl.optimize(S, S_db, S_q, method=method, enhance=enhance, candidates=cand,
                          calibrate="none")
        row[config_name(method, enhance, cand, "none")] = ap(r)
        row[config_name(method, enhance, cand, "max")] = ap(calibrate_result(r, "max"))
    t0 = time.perf_counter()
    d = prcl.optimize(S, S_db, S_q)
    row["defaults"] = ap(d)
    row["defaults seconds"] = time.perf_counter() - t0
    choice = d.choice
    row["paper"] = (row["mul"] if not large else float("nan"))
    row["seqslam"] = ap(baselines.seqslam(S))                         # OpenSeqSLAM's own search
    row["seqslam/centred"] = ap(baselines.seqslam(S, trajectory="centred"))   # prcl's variant
    row["delta"] = ap(baselines.delta(S, S_db, S_q))
    row["able"] = ap(baselines.able(S))
    row["opr"] = ap(baselines.opr(S))
    return row, choice


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", nargs="+", default=["packaged", "design", "heldback"], choices=SETS)
    ap.add_argument("--large", action="store_true", help="add the 4200 x 4000 routes")
    args = ap.parse_args()
    which = set(args.sets) | ({"large"} if args.large else set())
    warnings.simplefilter("ignore")
    print(machine_line(), "|", load(), "\n")
    rows = []
    for group, name, S, S_db, S_q, hard, soft in datasets(which):
        t0 = time.perf_counter()
        row, choice = run(S, S_db, S_q, hard, soft, group == "large")
        rows.append((group, name, row, choice))
        print(f"  {group} {name}: {time.perf_counter() - t0:.1f} s, defaults AP "
              f"{row['defaults']:.3f} ({choice.method}, "
              f"{'dense' if choice.candidates is None else 'K=%d' % choice.candidates}, "
              f"enhance {choice.enhance}, calibrate {choice.calibrate})", file=sys.stderr, flush=True)
    report(rows)


def report(rows):
    print("| set | dataset | defaults (its choice) | best prcl configuration | paper | "
          + " | ".join(BASELINES) + " | vs best baseline | vs best prcl |")
    print("|" + "---|" * (7 + len(BASELINES)))
    groups = {}
    for group, name, row, choice in rows:
        configs = {k: v for k, v in row.items() if k not in ("defaults", "defaults seconds", "paper")
                   and k not in BASELINES and np.isfinite(v)}
        best_cfg = max(configs, key=configs.get)
        best_base = max(row[b] for b in BASELINES)
        mode = "dense" if choice.candidates is None else f"K={choice.candidates}"
        print(f"| {group} | {name} | **{row['defaults']:.3f}** ({choice.method}, {mode}, "
              f"{choice.enhance or 'raw'}, cal {choice.calibrate}) | {configs[best_cfg]:.3f} "
              f"({best_cfg}) | {row['paper']:.3f} | "
              + " | ".join(f"{row[b]:.3f}" for b in BASELINES)
              + f" | {row['defaults'] - best_base:+.3f} | {row['defaults'] - configs[best_cfg]:+.3f} |")
        groups.setdefault(group, []).append(row)
    print()
    print("| set | datasets | defaults mean | paper mean | " + " | ".join(f"{b} mean" for b in BASELINES)
          + " | defaults below best baseline - 0.02 | below best prcl - 0.02 |")
    print("|" + "---|" * (6 + len(BASELINES)))
    for group, rs in groups.items():
        d = np.array([r["defaults"] for r in rs])
        base = np.array([[r[b] for b in BASELINES] for r in rs])
        best = np.array([max(v for k, v in r.items() if k not in ("defaults", "defaults seconds", "paper")
                             and k not in BASELINES and np.isfinite(v)) for r in rs])
        print(f"| {group} | {len(rs)} | {d.mean():.3f} | {np.nanmean([r['paper'] for r in rs]):.3f} | "
              + " | ".join(f"{m:.3f}" for m in base.mean(axis=0))
              + f" | {int(np.sum(d < base.max(axis=1) - 0.02))} | {int(np.sum(d < best - 0.02))} |")
    print()
    names = [k for k in rows[0][2] if k not in ("defaults", "defaults seconds", "paper")
             and k not in BASELINES]
    print("Every configuration (AP; /cand = candidates K = 25, /cal = calibrate='max'):\n")
    print("| dataset | " + " | ".join(names) + " |")
    print("|" + "---|" * (1 + len(names)))
    for group, name, row, choice in rows:
        print(f"| {name} | " + " | ".join(f"{row.get(n, float('nan')):.3f}" for n in names) + " |")


if __name__ == "__main__":
    main()
