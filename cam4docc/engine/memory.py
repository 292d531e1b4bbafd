"""Training memory of a model preset, known before a GPU is rented: one training step (forward,
loss, backward, AdamW) traced on fake tensors, which carry shapes and dtypes but no data, with
torch's ``MemTracker`` adding up every live tensor (parameters, gradients, optimiser state,
activations, temporaries). Nothing is computed, so the paper's configuration (18 images of
896 x 1600) is estimated on a laptop in minutes.

What the estimate holds: the bytes of the tensors a step keeps alive at its peak, as the training
loop runs it (Lightning's order: forward, ``zero_grad``, backward, step; the gradients of the
previous step still alive during the forward). What it leaves out: the CUDA context (~0.5 GB),
cuDNN workspaces and the caching allocator's fragmentation (typically 5-15 % on top; PyTorch's
``expandable_segments`` keeps it low). The fake tensors live on the CPU: mixed precision is CPU
autocast's, whose bf16 op list matches CUDA's for convolutions and matrix products.

``measure_training_memory`` checks the estimate against a real step on the CPU (the rise of the
process's resident set over the step, in a fresh process); ``benchmarks/bench_memory.py`` prints
both and the table of docs/training.md ("Training memory").
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from cam4docc.engine.profile import training_objects, training_step

GiB = 2**30
PRECISIONS = ("32", "bf16-mixed")
#: The GPU memory sizes the estimate is judged against (GB as sold: 24, 40, 48, 80).
GPU_SIZES_GIB = (24, 40, 48, 80)
#: What a real GPU process needs beyond the traced tensors: the CUDA context and kernels' workspaces
#: (a fixed ~1 GiB), and the caching allocator's fragmentation (a tenth of the peak). A rule of
#: thumb from PyTorch's allocator, not measured here (no GPU): docs/training.md says so.
CUDA_OVERHEAD_BYTES = 1 * GiB
FRAGMENTATION = 0.10


class _AssumeValidData(TorchDispatchMode):
    """Fake tensors have no values: every Python scalar read from one (``bool(x.any())`` of an
    input check, ``step.item()`` in AdamW) is answered with a neutral value: False for a boolean
    (checks pass: the data is assumed valid), 1 for a number (AdamW's step count); a selection
    by values (``nonzero``, boolean-mask indexing, as in the reference's warp) keeps every
    element, an upper bound of its memory; ``bincount`` counts into ``minlength`` bins."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten._local_scalar_dense.default:
            return False if args[0].dtype == torch.bool else 1
        if func is torch.ops.aten.nonzero.default:
            return torch.empty((args[0].numel(), args[0].dim()), dtype=torch.long, device=args[0].device)
        if func is torch.ops.aten.bincount.default:  # (values assumed below ``minlength``)
            weights = args[1] if len(args) > 1 else (kwargs or {}).get("weights")
            length = max(int(args[2] if len(args) > 2 else (kwargs or {}).get("minlength", 0)), 1)
            dtype = torch.long if weights is None else weights.dtype
            return torch.zeros(length, dtype=dtype, device=args[0].device)
        if func in _MASK_INDEXING and any(_is_mask(index) for index in args[1]):
            args = (args[0], _keep_everything(args[1]), *args[2:])
        return func(*args, **(kwargs or {}))


_MASK_INDEXING = (torch.ops.aten.index.Tensor, torch.ops.aten.index_put.default, torch.ops.aten.index_put_.default)


def _is_mask(index) -> bool:
    return index is not None and index.dtype == torch.bool


def _keep_everything(indices: list) -> list:
    """Boolean masks among ``indices`` replaced by integer indices of every element (their worst
    case: each of its ``dim`` index tensors as long as the mask has elements)."""
    replaced = []
    for index in indices:
        if _is_mask(index):
            replaced += [torch.zeros(index.numel(), dtype=torch.long, device=index.device)] * index.dim()
        else:
            replaced.append(index)
    return replaced


def fits(peak_bytes: int, gpu_gib: float) -> bool:
    """Whether a step whose traced peak is ``peak_bytes`` fits a GPU of ``gpu_gib`` GiB, with the
    CUDA context and the allocator's fragmentation on top (``CUDA_OVERHEAD_BYTES``,
    ``FRAGMENTATION``)."""
    return peak_bytes * (1 + FRAGMENTATION) + CUDA_OVERHEAD_BYTES <= gpu_gib * GiB


def _device_peak_tracker():
    """torch's ``MemTracker``, keeping only the device-wide peak: its per-module peaks walk every
    module at every operation (two thirds of the time of a traced step of the tiny preset), and
    the totals are all this estimate reports. (Both overrides are of MemTracker's private hooks.)"""
    from copy import deepcopy

    from torch.distributed._tools.mem_tracker import _TOTAL_KEY, MemTracker

    class DevicePeakTracker(MemTracker):
        def _track_module_params_and_buffers(self, module, install_grad_hooks: bool = True):
            # MemTracker hooks the gradient of every parameter of a module, which a frozen one
            # (requires_grad False: the reference's stem) refuses: such a module's trainable
            # parameters are hooked from their own sub-modules instead
            trainable = all(parameter.requires_grad for parameter in module.parameters())
            return super()._track_module_params_and_buffers(module, install_grad_hooks and trainable)

        def _update_peak_stats(self, peak_state) -> None:  # (a private hook of MemTracker)
            for device, snapshot in self._curr_mem_snap.items():
                if self._peak_mem.get(device, 0) < snapshot[_TOTAL_KEY]:
                    self._peak_mem[device] = snapshot[_TOTAL_KEY]
                    self._peak_mem_snap[device] = deepcopy(snapshot)

    return DevicePeakTracker()


def _check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: choose one of {', '.join(PRECISIONS)}")


def estimate_training_memory(cfg, batch_size: int = 1, precision: str = "32") -> dict[str, Any]:
    """Peak tensor memory of one steady-state training step of ``cfg`` (a ``ModelConfig``) at
    ``batch_size`` samples, traced on fake tensors. Returns bytes: ``peak`` (the total at the
    step's peak) with its ``peak_parts`` (Parameter, Buffer, Gradient, Optstate, Activation,
    Temp, Other), ``before_step`` (what is alive when the step starts: weights, the previous
    step's gradients, the optimiser state, the batch) and ``step_rise`` = peak - before_step."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    _check_precision(precision)
    with FakeTensorMode(), _AssumeValidData(), warnings.catch_warnings():
        # (its module tracker warns for each module the checkpointed blocks' recomputation re-enters)
        warnings.filterwarnings("ignore", message="Module is None", category=UserWarning)
        model, loss_fn, optimizer, batch = training_objects(cfg, batch_size)
        # a warm-up step creates the optimiser state and the gradients a steady-state step starts with
        training_step(model, loss_fn, optimizer, batch, precision)
        tracker = _device_peak_tracker()
        tracker.track_external(model, optimizer, *batch.values())
        with tracker:
            before = tracker.get_tracker_snapshot("current")[torch.device("cpu")]["Total"]
            training_step(model, loss_fn, optimizer, batch, precision)
        peak = tracker.get_tracker_snapshot("peak")[torch.device("cpu")]
    total = peak.pop("Total")
    return {
        "batch_size": batch_size,
        "precision": precision,
        "checkpointing": bool(getattr(cfg, "checkpointing", False)),
        "peak": int(total),
        "peak_parts": {str(getattr(name, "value", name)): int(value) for name, value in peak.items()},
        "before_step": int(before),
        "step_rise": int(total - before),
    }


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def _measure_in_this_process(cfg, batch_size: int, precision: str) -> dict[str, Any]:
    model, loss_fn, optimizer, batch = training_objects(cfg, batch_size)
    training_step(model, loss_fn, optimizer, batch, precision)  # warm-up, as in the estimate
    with open("/proc/self/clear_refs", "w") as clear:  # "5": reset the peak resident set (VmHWM)
        clear.write("5")
    before = _status_kib("VmRSS")
    training_step(model, loss_fn, optimizer, batch, precision)
    return {"rss_before_step": before * 1024, "peak_rss": _status_kib("VmHWM") * 1024,
            "step_rise": (_status_kib("VmHWM") - before) * 1024}


def measure_training_memory(cfg, batch_size: int = 1, precision: str = "32", threads: int = 1) -> dict[str, Any]:
    """The real counterpart of ``estimate_training_memory``'s ``step_rise``: the rise of the
    resident set over one steady-state CPU training step (bytes), in a fresh process whose
    allocator returns every large block to the system when it is freed (glibc's
    ``MALLOC_MMAP_THRESHOLD_``), so that the resident set follows the live tensors."""
    from cam4docc.config import to_dict

    _check_precision(precision)
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": str(1 << 16), "OMP_NUM_THREADS": str(threads)}
    request = json.dumps({"model": to_dict(cfg), "batch_size": batch_size, "precision": precision})
    proc = subprocess.run([sys.executable, "-m", "cam4docc.engine.memory"], input=request, capture_output=True,
                          text=True, env=env)
    if proc.returncode:
        raise RuntimeError(f"the measured training step failed: {proc.stderr.strip().splitlines()[-1:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _main() -> None:
    from cam4docc.config import from_dict
    from cam4docc.models import ModelConfig

    request = json.loads(sys.stdin.read())
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    cfg = from_dict(ModelConfig, request["model"])
    print(json.dumps(_measure_in_this_process(cfg, request["batch_size"], request["precision"])))


if __name__ == "__main__":
    _main()
