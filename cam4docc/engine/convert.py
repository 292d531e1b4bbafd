"""``cam4docc convert-checkpoint --from reference IN.pth --out OUT.ckpt [--config ocfnet-v1.1]``:
a checkpoint of the reference implementation (github haomo-ai/Cam4DOcc; mmcv's ``state_dict`` +
``meta``) -> a cam4docc checkpoint that ``cam4docc predict --ckpt`` uses as is.

The input is read with ``torch.load(weights_only=True)`` (nothing in it can run code); its
tensors are renamed by ``cam4docc.models.reference_keys`` and must fit the preset's model
exactly: a missing, unexpected or misshapen tensor is a one-line error naming them. The output
holds the resolved preset (``--config``, one of the reference presets) and the weights under the
names ``predict`` loads strictly."""

from __future__ import annotations

import argparse
import io as _bytes
from typing import Any

EXAMPLE = "cam4docc convert-checkpoint --from reference epoch_24.pth --out ocfnet-v1.1.ckpt"
SOURCES = ("reference", "powerbev", "occprophet")  # powerbev, occprophet: convert_powerbev, convert_occprophet


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--from", dest="source", required=True, choices=SOURCES,
                        help="whose checkpoint IN is: reference (haomo-ai/Cam4DOcc, mmcv state_dict + meta) or "
                             "powerbev (EdwardLeeLPZ/PowerBEV, its Lightning checkpoint) or "
                             "occprophet (JLChen-C/OccProphet, mmcv state_dict + meta)")
    parser.add_argument("input", metavar="IN", help="the checkpoint to convert (.pth)")
    parser.add_argument("--out", required=True, help="the cam4docc checkpoint to write (.ckpt)")
    parser.add_argument("--config", default=None,
                        help="the preset the weights belong to (ocfnet-v1.1 (default) | ocfnet-v1.2 | their _lyft "
                             "variants; --from powerbev: powerbev (default); --from occprophet: occprophet (default), "
                             "occprophet-task2..4, occprophet_lyft)")


def reference_state_dict(checkpoint: Any, source: str) -> dict:
    """The tensors of an mmcv checkpoint (``state_dict``, or a bare state dict), ``module.``
    prefixes (DDP) removed."""
    from cam4docc.config import ConfigError

    state = checkpoint.get("state_dict", checkpoint) if isinstance(checkpoint, dict) else None
    if not isinstance(state, dict) or not state:
        raise ConfigError(f"{source}: not an mmcv checkpoint (no 'state_dict' of tensors)")
    return {key.removeprefix("module."): value for key, value in state.items()}


def convert(input_path: str, out: str, config_name: str = "ocfnet-v1.1", from_state=None,
            source: str = "reference") -> dict[str, Any]:
    """Convert ``input_path`` (a reference checkpoint) to ``out`` for the preset ``config_name``;
    returns a summary (tensors, parameters, the reference's ``meta`` keys). ``from_state``: the
    key map (``from_reference_state``'s signature; another mmcv-format ``source``'s, e.g. OccProphet's)."""
    import dataclasses

    import torch

    from cam4docc.config import resolve_config_path, to_dict
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.module import CHECKPOINT_KEY
    from cam4docc.io.atomic import atomic_write_bytes
    from cam4docc.models import build_model
    from cam4docc.models.reference_keys import from_reference_state
    from cam4docc.models.weights_file import load_weights_file

    checkpoint = load_weights_file(input_path, "convert-checkpoint IN")
    reference = reference_state_dict(checkpoint, input_path)
    config = load_experiment(resolve_config_path(config_name))
    with torch.device("meta"):
        model = build_model(dataclasses.replace(config.model, pretrained=None, pretrained_path=None))
    state = (from_state or from_reference_state)(reference, model.state_dict(), f"{input_path} (for {config_name})")
    payload = {
        "state_dict": {f"model.{key}": value.detach().clone() for key, value in state.items()},
        CHECKPOINT_KEY: {"config": to_dict(config), "skipped_batches": 0,
                         "converted_from": {"source": source, "file": str(input_path)}},
    }
    buffer = _bytes.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(out, buffer.getvalue())
    meta = checkpoint.get("meta") if isinstance(checkpoint, dict) else None
    return {"tensors": len(state), "parameters": sum(v.numel() for v in state.values() if v.is_floating_point()),
            "meta_keys": sorted(meta) if isinstance(meta, dict) else []}


def run(args: argparse.Namespace) -> int:
    from cam4docc.errors import UserError
    from cam4docc.models.reference_keys import KeyMapError

    if args.source == "occprophet":
        from cam4docc.engine import convert_occprophet

        return convert_occprophet.run(args)
    if args.source == "powerbev":
        from cam4docc.engine import convert_powerbev

        return convert_powerbev.run(args)
    args.config = args.config or "ocfnet-v1.1"
    try:
        summary = convert(args.input, args.out, args.config)
    except KeyMapError as error:
        raise UserError(str(error)) from error
    print(f"{args.out}: {summary['tensors']} tensors of the reference's {args.config} "
          f"({summary['parameters'] / 1e6:.2f} M values)")
    return 0
