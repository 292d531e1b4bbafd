"""``cam4docc convert-checkpoint --from occprophet IN.pth --out OUT.ckpt [--config occprophet]``:
a checkpoint of OccProphet (github JLChen-C/OccProphet, e.g. its released
``OccProphet_4x1_inf-GMO_nuscenes.pth``; mmcv's ``state_dict`` + ``meta``, as the reference's) -> a
cam4docc checkpoint that ``cam4docc predict --ckpt`` uses as is.

The file is read with ``torch.load(weights_only=True)`` (nothing in it can run code); its tensors
are renamed by ``cam4docc.models.occprophet_keys`` and must fit the preset's model exactly (a
missing, unexpected or misshapen tensor is a one-line error naming them). Its fp16 checkpoints
(tasks 3 and 4) hold half-precision convs: they come back as float32. ``--config`` names the
preset (``occprophet``, ``occprophet-task2`` .. ``-task4``, ``occprophet_lyft`` or a YAML whose
model is ``name: occprophet``); the task decides the classes (2 for tasks 1 / 2, 3 for 3 / 4)."""

from __future__ import annotations

import argparse
from typing import Any

DEFAULT_CONFIG = "occprophet"


def convert(input_path: str, out: str, config_name: str = DEFAULT_CONFIG) -> dict[str, Any]:
    """Convert ``input_path`` (an OccProphet checkpoint) to ``out`` for the preset ``config_name``;
    returns the summary of ``convert.convert``."""
    from cam4docc.config import ConfigError, resolve_config_path
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.convert import convert as convert_mmcv
    from cam4docc.models.occprophet_keys import from_occprophet_state

    name = load_experiment(resolve_config_path(config_name)).model.name
    if name != "occprophet":
        raise ConfigError(f"--config {config_name}: its model is {name!r}; --from occprophet needs an occprophet "
                          "preset (occprophet, occprophet-task2..4, occprophet_lyft)")
    return convert_mmcv(input_path, out, config_name, from_state=from_occprophet_state, source="occprophet")


def run(args: argparse.Namespace) -> int:
    from cam4docc.errors import UserError
    from cam4docc.models.reference_keys import KeyMapError

    config = args.config or DEFAULT_CONFIG
    try:
        summary = convert(args.input, args.out, config)
    except KeyMapError as error:
        raise UserError(str(error)) from error
    print(f"{args.out}: {summary['tensors']} tensors of OccProphet's {config} "
          f"({summary['parameters'] / 1e6:.2f} M values)")
    return 0
