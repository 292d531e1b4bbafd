"""OCFNet's cost: parameters and FLOPs of the paper / efficient / tiny presets counted with torch's
FLOP counter on the meta device (beside the paper's 370 M parameters and 6434 "GFLOPs", which are
most likely multiply-accumulates), one real CPU training step of the tiny preset, and the
prediction-time upsampling of one sequence's logits (5 x 2 x 128 x 128 x 10) to the full
512 x 512 x 40 grid.

The last line is the headline: the efficient preset's FLOPs as a fraction of the paper preset's
(the target is at most 1/3)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import make_parser, report  # noqa: E402


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads for the timed parts (default 1)")
    parser.add_argument("--no-train-step", action="store_true", help="skip the tiny training step")
    args = parser.parse_args()

    import torch

    from cam4docc.engine.profile import count_model, measure_train_step
    from cam4docc.models import load_model_config, upsample_to_grid

    torch.set_num_threads(args.threads)
    figures = {}
    counts = {}
    for preset in ("paper", "efficient", "tiny"):
        counts[preset] = count_model(load_model_config(preset))
        figures[f"{preset}_parameters_M"] = round(counts[preset]["parameters"] / 1e6, 2)
        figures[f"{preset}_gflops_torch"] = round(counts[preset]["gflops_torch"], 2)
        figures[f"{preset}_gmacs"] = round(counts[preset]["gmacs"], 2)
    figures["paper_parameters_vs_paper_370M"] = round(counts["paper"]["parameters"] / 370e6, 3)
    figures["paper_gmacs_vs_paper_6434"] = round(counts["paper"]["gmacs"] / 6434, 3)
    if not args.no_train_step:
        step = measure_train_step(load_model_config("tiny"), threads=args.threads, steps=2)
        figures["tiny_train_step_seconds_wall"] = round(step["seconds_wall"], 3)
        figures["tiny_train_step_seconds_cpu"] = round(step["seconds_cpu"], 3)
        figures["tiny_train_step_peak_rss_mib"] = round(step["peak_rss_mib"], 1)

    logits = torch.randn(5, 2, 128, 128, 10)
    flow = torch.randn(5, 3, 128, 128, 10)
    for with_flow in (False, True):
        start = time.process_time()
        upsample_to_grid(logits, (512, 512, 40), chunk_size=32, flow=flow if with_flow else None)
        key = "upsample_sequence_cpu_seconds" + ("_with_flow" if with_flow else "")
        figures[key] = round(time.process_time() - start, 3)
    ratio = counts["efficient"]["gflops_torch"] / counts["paper"]["gflops_torch"]
    report("efficient_flops_vs_paper_preset", round(ratio, 4), "ratio", figures, args.json)


if __name__ == "__main__":
    main()
