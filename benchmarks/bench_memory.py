"""Training memory per GPU, known before renting one: the peak tensor memory of one training
step (batch 1 per GPU, 6 cameras, 3 input frames, the presets' 896 x 1600 images) of the `paper`
and `ocfnet-v1.1` presets in fp32 and bf16 mixed precision, with and without activation
checkpointing (`model.checkpointing`), estimated on fake tensors (`cam4docc.engine.memory`:
nothing is computed, about a minute each), and which GPU sizes each fits.

First the estimate is checked against real CPU training steps at reduced sizes (the rise of the
resident set over a step, in a fresh process): the tiny preset, and the paper preset at 128 x 224
images with 0.8 m voxels (64 x 64 x 5), each with checkpointing off and on.

The last line is the headline: the default GPU recipe's estimated peak (the paper preset, its
bf16-mixed precision, checkpointing on)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import make_parser, report  # noqa: E402

GiB = 2**30
FULL_SIZE_PRESETS = ("paper", "ocfnet-v1.1")
#: Reduced sizes of the check against real steps: (preset, model overrides).
CHECKS = (("tiny", {}), ("paper", {"image_size": (128, 224), "voxel_factor": 8}))


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads of the real steps (default 2)")
    parser.add_argument("--no-check", action="store_true", help="skip the check against real CPU steps")
    parser.add_argument("--presets", nargs="+", default=list(FULL_SIZE_PRESETS), help="full-size presets to estimate")
    args = parser.parse_args()

    from cam4docc.engine import memory
    from cam4docc.models import load_model_config

    figures: dict = {}
    if not args.no_check:
        for preset, overrides in CHECKS:
            for checkpointing in (False, True):
                cfg = dataclasses.replace(load_model_config(preset), checkpointing=checkpointing, **overrides)
                estimate = memory.estimate_training_memory(cfg)["step_rise"]
                measured = memory.measure_training_memory(cfg, threads=args.threads)["step_rise"]
                key = f"check_{preset}{'_reduced' if overrides else ''}{'_checkpointed' if checkpointing else ''}"
                figures[f"{key}_estimate_mib"] = round(estimate / 2**20, 1)
                figures[f"{key}_measured_mib"] = round(measured / 2**20, 1)
                figures[f"{key}_estimate_vs_measured"] = round(estimate / measured, 3)

    print(f"{'preset':12s} {'precision':11s} {'checkpointing':13s} {'peak GiB':>9s}  "
          + "  ".join(f"{size} GB" for size in memory.GPU_SIZES_GIB))
    headline = None
    for preset in args.presets:
        for precision in memory.PRECISIONS:
            for checkpointing in (False, True):
                cfg = dataclasses.replace(load_model_config(preset), checkpointing=checkpointing)
                estimate = memory.estimate_training_memory(cfg, precision=precision)
                peak = estimate["peak"] / GiB
                key = f"{preset}_{precision}{'_checkpointed' if checkpointing else ''}"
                figures[f"{key}_peak_gib"] = round(peak, 2)
                figures[f"{key}_activations_gib"] = round(estimate["peak_parts"].get("Activation", 0) / GiB, 2)
                fitting = ("yes" if memory.fits(estimate["peak"], size) else "no" for size in memory.GPU_SIZES_GIB)
                print(f"{preset:12s} {precision:11s} {'on' if checkpointing else 'off':13s} {peak:9.1f}  "
                      + "  ".join(f"{answer:>5s}" for answer in fitting))
                if (preset, precision, checkpointing) == ("paper", "bf16-mixed", True):
                    headline = round(peak, 2)
    if headline is None:
        headline = max(value for key, value in figures.items() if key.endswith("_peak_gib"))
    report("paper_bf16_checkpointed_peak_gib", headline, "GiB", figures, args.json)


if __name__ == "__main__":
    main()
