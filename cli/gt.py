"""prcl gt: ground truth (GThard / GTsoft) from positions or frame indices, to an .npz."""
from __future__ import annotations

import re

import click

from prcl import io
from prcl.eval.ground_truth import (DENSE_MAX_CELLS, frames_ground_truth, ground_truth,
                                    read_position_pair, save_ground_truth, summary)

from . import options

#: GThard's radius in metres (gmberton/VPR-methods-evaluation's positive_dist_threshold).
DEFAULT_RADIUS = 25.0


def _shape(ctx, param, value):
    if value is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX,]\s*(\d+)\s*", value)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise click.BadParameter(f"{value!r} is not M x N (e.g. 200x150 or 200,150)", ctx=ctx,
                                 param=param)
    return int(m.group(1)), int(m.group(2))


def _check_usage(db_pos, q_pos, radius, soft_radius, utm_zone, frames, offset, soft_frames,
                 shape, like, key):
    positions = db_pos is not None or q_pos is not None
    if positions and frames is not None:
        raise click.UsageError("give either --db-pos/--q-pos (positions) or --frames (frame "
                               "indices), not both")
    if not positions and frames is None:
        raise click.UsageError("missing --db-pos and --q-pos (positions), or --frames K")
    if positions:
        if db_pos is None or q_pos is None:
            raise click.UsageError("--db-pos and --q-pos go together: give both")
        for name, value in (("--offset", offset), ("--soft-frames", soft_frames),
                            ("--shape", shape), ("--like", like), ("--key", key)):
            if value is not None:
                raise click.UsageError(f"{name} goes with --frames, not with positions")
        hard = DEFAULT_RADIUS if radius is None else radius
        if soft_radius is not None and soft_radius < hard:
            raise click.UsageError(f"--soft-radius {soft_radius:g} is below --radius {hard:g}: "
                                   "GTsoft holds GThard")
        return
    for name, value in (("--radius", radius), ("--soft-radius", soft_radius),
                        ("--utm-zone", utm_zone)):
        if value is not None:
            raise click.UsageError(f"{name} goes with positions (--db-pos/--q-pos), not with --frames")
    if (shape is None) == (like is None):
        raise click.UsageError("--frames needs the matrix size: --shape MxN or --like FILE (not both)")
    if key is not None and like is None:
        raise click.UsageError("--key goes with --like")
    if soft_frames is not None and soft_frames < frames:
        raise click.UsageError(f"--soft-frames {soft_frames} is below --frames {frames}: GTsoft "
                               "holds GThard")


@click.command("gt", short_help="Ground truth from positions or frame indices (.npz).")
@click.option("--db-pos", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
              help="Database positions: CSV with a header easting,northing (metres) or lat,lon "
                   "(degrees, to UTM), or image names @UTM_east@UTM_north@... (a list, or a CSV "
                   "name column); one row per database image, in the order of S's rows.")
@click.option("--q-pos", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
              help="Query positions, in the same forms (the order of S's columns).")
@click.option("--radius", type=click.FloatRange(min=0.0), default=None, metavar="M",
              help="GThard: database images within M metres of the query (<= M). [default: 25]")
@click.option("--soft-radius", type=click.FloatRange(min=0.0), default=None, metavar="M",
              help="GTsoft: within M metres (>= --radius); matches tolerated, not required.")
@click.option("--utm-zone", metavar="ZONE", default=None,
              help="UTM zone for lat,lon files (e.g. 32 or 32N, 56S). Default: the zone of the "
                   "first database position.")
@click.option("--frames", type=click.IntRange(min=0), default=None, metavar="K",
              help="Frame-indexed sequences: GThard[i, j] = |i - (j + offset)| <= K.")
@click.option("--offset", type=int, default=None, metavar="D",
              help="With --frames: database frame of query 0 (default 0).")
@click.option("--soft-frames", type=click.IntRange(min=0), default=None, metavar="K",
              help="With --frames: GTsoft within K frames (>= --frames).")
@click.option("--shape", metavar="MxN", default=None, callback=_shape,
              help="With --frames: M database and N query images.")
@click.option("--like", metavar="FILE", type=click.Path(exists=True, dir_okay=False), default=None,
              help="With --frames: take M x N from this similarity matrix (.npy/.npz/.mat/.csv).")
@options.key_option("--like file")
@click.option("--sparse/--dense", "sparse", default=None,
              help=f"Store scipy.sparse CSR / dense arrays. Default: sparse above "
                   f"{DENSE_MAX_CELLS:.0e} cells (M x N).".replace("e+0", "e"))
@options.output_opt((".npz",))
@options.verbosity_opts
@options.handle_errors
def gt(db_pos, q_pos, radius, soft_radius, utm_zone, frames, offset, soft_frames, shape, like,
       key, sparse, output):
    """Write the ground truth GThard (and GTsoft) of a database / query pair to an .npz:
    M x N booleans, rows = database images, columns = queries, as `prcl eval --gt` reads.

    From positions: GThard marks the database images within --radius metres of each
    query (the 25 m of gmberton/VPR-methods-evaluation; the boundary counts), found with a
    KD-tree. From frame indices (--frames K): database frame i matches query frame j where
    |i - (j + offset)| <= K.

    A large M x N (above 1e8 cells) is stored sparse: scipy.sparse.load_npz reads GThard;
    prcl eval --gt, prcl online --gt and prcl optimize --gt read both (prcl.io.load_ground_truth).

    \b
    Examples:
      prcl gt --db-pos DB.csv --q-pos Q.csv --radius 25 --soft-radius 40 -o gt.npz
      prcl gt --frames 2 --like S.npy -o gt.npz
    """
    _check_usage(db_pos, q_pos, radius, soft_radius, utm_zone, frames, offset, soft_frames,
                 shape, like, key)
    facts = {}
    if frames is None:
        radius = DEFAULT_RADIUS if radius is None else radius
        db, q = read_position_pair(db_pos, q_pos, utm_zone)
        GThard, GTsoft = ground_truth(db, q, radius, soft_radius, sparse=sparse)
        facts.update(radius=radius, soft_radius=soft_radius, db_positions=db.kind,
                     q_positions=q.kind)
        zone = next((p for p in (db, q) if p.zone is not None), None)
        if zone is not None:
            facts["utm_zone"] = f"{zone.zone}{'S' if zone.south else 'N'}"
        what = f"radius {radius:g} m" + (f", soft {soft_radius:g} m" if soft_radius is not None else "")
    else:
        if like is not None:
            A, lab = io.load_array(like, key, ("S",), "--key")
            if A.ndim != 2:
                raise click.ClickException(f"{lab}: must be a 2-D matrix, got shape {A.shape}")
            shape = tuple(int(s) for s in A.shape)
        offset = 0 if offset is None else offset
        GThard, GTsoft = frames_ground_truth(shape[0], shape[1], frames, offset, soft_frames,
                                             sparse)
        facts.update(frames=frames, offset=offset, soft_frames=soft_frames)
        what = f"|i - (j + {offset})| <= {frames}" + (
            f", soft <= {soft_frames}" if soft_frames is not None else "")
    s = summary(GThard, GTsoft)
    save_ground_truth(output, GThard, GTsoft, facts)
    soft = f", GTsoft {s['soft']} true" if "soft" in s else ""
    options.info(f"{output}: GThard {s['M']} x {s['N']} ({'sparse' if s['sparse'] else 'dense'}), "
                 f"{s['hard']} true, {s['queries_matched']} of {s['N']} queries with a match"
                 f"{soft} ({what})")
    if s["hard"] == 0:
        options.info("warning: no query has a match: positions in other units or another zone?")
