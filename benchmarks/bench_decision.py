"""Decision-rule benchmark: which logit adjustment should a trained forecaster predict with?

For each zoo entry (``--entries``; default: the task-1 entries whose occupancy is an argmax, every
one but PowerBEV-3D), forecasts a built world's splits at each ``--taus`` value of
``model.logit_adjustment`` (``cam4docc.models.decision``: the argmax of logits - tau x log of the
loss's class weights) and scores task 1 GMO: IoU_c, IoU_f, the held IoU_f of its own t = 0 and the
motion gain. The entry's tau is chosen on ``--choose-on`` (default: the world's ``train`` split,
the sequences the zoo trained on, so no scored val or unseen scene picks it): the tau of the
highest mean of IoU_c and IoU_f (the benchmark's two headline figures; the first of a tie).
``--score NAME=BUILT:SPLIT`` adds worlds that are scored, not chosen on; ``--checkpoints
NAME=CKPT`` sweeps training checkpoints of the same world as well (a run of your own).
``--save-zoo`` writes each entry's choice into it (``cam4docc.zoo.set_decision``: the config's
``model.logit_adjustment``, the sweep's record, and ``val_scores`` at the chosen tau).

    python benchmarks/bench_decision.py --world bf --json decision.json --score unseen=bs/built:train

``--world`` is a ``bench_forecast.py --out`` folder (its ``built/``; the zoo's world is rebuilt by
``bench_forecast.py --reuse-world`` with the zoo's world flags, docs/training.md). About 100 s of
one CPU thread per entry and tau on the zoo's world (128 train + 32 val sequences, and the
``--score`` worlds of docs/training.md, "The decision rule").
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_forecast import SCORED_TASK, score  # noqa: E402
from common import make_parser, portable_command, report  # noqa: E402


def default_entries() -> list[str]:
    """The shipped task-1 entries whose occupancy is the argmax of logits (not PowerBEV-3D's)."""
    from cam4docc import zoo

    return [e.name for e in zoo.list_entries() if e.task == SCORED_TASK and e.provenance["config"]["model"]["name"]
            != "powerbev"]


def score_split(ckpt: Path, built: Path, split: str, tau: float, work: Path) -> dict[str, float]:
    """Task-1 GMO figures (``bench_forecast.score``) of the checkpoint's forecast of ``split`` at
    logit adjustment ``tau``."""
    from cam4docc.engine.predict import predict

    pred = work / f"{split}_{tau:g}"
    predict(str(ckpt), str(built), str(pred), split=split, workers=0, with_flow=False, overwrite=True,
            logit_adjustment=tau)
    return score(built, pred, split)


def choose(rows: dict[float, dict[str, float]]) -> float:
    """The tau of the highest mean of IoU_c and IoU_f (the smallest tau of a tie)."""
    return max(sorted(rows), key=lambda tau: (rows[tau]["IoU_c"] + rows[tau]["IoU_f"]) / 2)


def format_rows(entry: str, worlds: dict[str, dict[float, dict[str, float]]], chosen: float) -> str:
    lines = [f"{entry} (chosen tau {chosen:g})",
             f"  {'world':<14} {'tau':>5} {'IoU_c':>7} {'IoU_f':>7} {'held IoU_f':>10} {'motion gain':>11}"]
    for world, rows in worlds.items():
        for tau, row in rows.items():
            mark = " *" if tau == chosen else ""
            lines.append(f"  {world:<14} {tau:>5g} {row['IoU_c']:>7.2f} {row['IoU_f']:>7.2f} "
                         f"{row['held_IoU_f']:>10.2f} {row['motion_gain']:>11.2f}{mark}")
    return "\n".join(lines)


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--world", required=True, help="a bench_forecast.py --out folder (its built/ is used)")
    parser.add_argument("--entries", nargs="+", default=None,
                        help="zoo entries (default: the task-1 argmax ones, unless --checkpoints are given)")
    parser.add_argument("--checkpoints", nargs="+", default=[], metavar="NAME=CKPT",
                        help="training checkpoints to sweep as well (never written: --save-zoo is for entries)")
    parser.add_argument("--taus", default="0,0.25,0.5,0.75,1,1.25", help="comma-separated logit adjustments")
    parser.add_argument("--choose-on", default="train", help="split of --world the tau is chosen on")
    parser.add_argument("--score", action="append", default=[], metavar="NAME=BUILT:SPLIT",
                        help="another world to score (not to choose on); repeatable")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--save-zoo", action="store_true", help="write each entry's chosen tau into the zoo")
    parser.add_argument("--zoo-dir", default=None, help="zoo folder (default: the package's)")
    args = parser.parse_args()
    import torch

    from cam4docc import zoo

    torch.set_num_threads(args.threads)
    taus = [float(t) for t in args.taus.split(",")]
    built = Path(args.world) / "built"
    worlds = {f"{args.choose_on} (choice)": (built, args.choose_on), "val": (built, "val")}
    for item in args.score:
        name, _, where = item.partition("=")
        root, _, split = where.rpartition(":")
        if not (name and root and split):
            raise SystemExit(f"--score {item!r}: expected NAME=BUILT:SPLIT")
        worlds[name] = (Path(root), split)
    zoo_dir = {"zoo_dir": args.zoo_dir} if args.zoo_dir else {}
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-decision-") as tmp:
        checkpoints = dict(item.partition("=")[::2] for item in args.checkpoints)
        if any(not (name and path) for name, path in checkpoints.items()):
            raise SystemExit(f"--checkpoints {' '.join(args.checkpoints)}: expected NAME=CKPT")
        entries = args.entries if args.entries is not None else ([] if checkpoints else default_entries())
        for name in [*entries, *checkpoints]:
            work = Path(tmp) / name
            ckpt = Path(checkpoints[name]) if name in checkpoints else zoo.as_checkpoint(name, work / "entry.ckpt",
                                                                                          **zoo_dir)
            scored: dict[tuple[Path, str], dict[float, dict[str, float]]] = {}  # --choose-on val: val once
            for world, (root, split) in worlds.items():
                if (root, split) not in scored:
                    scored[root, split] = {tau: score_split(ckpt, root, split, tau, work / world.split()[0])
                                           for tau in taus}
            sweeps = {world: scored[where] for world, where in worlds.items()}
            chosen = choose(sweeps[f"{args.choose_on} (choice)"])
            print(format_rows(name, sweeps, chosen) + "\n", flush=True)
            results[name] = {"chosen": chosen, "sweeps": {w: {f"{t:g}": r for t, r in s.items()}
                                                          for w, s in sweeps.items()}}
            if args.save_zoo and name not in checkpoints:
                zoo.set_decision(name, chosen, {"chosen_on": f"{args.choose_on} split of the zoo's world",
                                                "rule": "highest mean of IoU_c and IoU_f (task 1 GMO)",
                                                "command": portable_command(__file__, sys.argv[1:]),
                                                "sweep": results[name]["sweeps"][f"{args.choose_on} (choice)"]},
                                 sweeps["val"][chosen], **zoo_dir)
    first = next(iter(results))
    report(f"{first}_chosen_logit_adjustment", results[first]["chosen"], "",
           {"taus": taus, "worlds": {w: f"{r}:{s}" for w, (r, s) in worlds.items()}, "entries": results}, args.json)


if __name__ == "__main__":
    main()
