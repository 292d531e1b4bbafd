"""The model zoo (cam4docc.zoo): half-precision entries with provenance, strict loading, and every
shipped entry loading into the current model (a model change that breaks one fails here)."""

import json

import pytest
import torch

from cam4docc import zoo
from cam4docc.engine.config import load_experiment
from cam4docc.models import build_model

PROVENANCE = {"command": "python benchmarks/bench_forecast.py --steps 1", "world": {"seed": 7, "scenes": 2},
              "steps": 1, "minutes": 0.1}


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    config = load_experiment("baselines/static_world", ["task=1"])
    return config, build_model(config.model)


def test_save_list_load_round_trip(tiny, tmp_path):
    config, model = tiny
    entry = zoo.save(model, config, "static-world", "OpenOccupancy-C (static world)", PROVENANCE, zoo_dir=tmp_path)
    assert entry.name == "static-world_task1" and entry.task == 1
    assert [e.name for e in zoo.list_entries(tmp_path)] == ["static-world_task1"]
    record = json.loads((tmp_path / "static-world_task1.json").read_text())
    for key in ("command", "commit", "world", "steps", "minutes", "machine", "config", "parameters"):
        assert key in record, key
    stored = torch.load(entry.weights, weights_only=True)
    assert all(v.dtype == torch.float16 for v in stored.values() if v.is_floating_point())
    loaded_config, loaded = zoo.load("static-world_task1", tmp_path)
    assert loaded_config.model == config.model and not loaded.training
    for key, value in model.state_dict().items():
        expected = value.half().float() if value.is_floating_point() else value
        assert torch.equal(loaded.state_dict()[key], expected), key


def test_as_checkpoint_is_a_training_checkpoint(tiny, tmp_path):
    from cam4docc.engine.module import load_checkpoint

    config, model = tiny
    zoo.save(model, config, "static-world", "static world", PROVENANCE, zoo_dir=tmp_path)
    loaded_config, state, _ = load_checkpoint(zoo.as_checkpoint("static-world_task1", tmp_path / "x.ckpt", tmp_path))
    assert loaded_config.task == 1 and set(state) == set(model.state_dict())


def test_set_decision_changes_the_rule_and_record_not_the_weights(tiny, tmp_path):
    config, model = tiny
    entry = zoo.save(model, config, "static-world", "static world", {**PROVENANCE, "val_scores": {"IoU_c": 1.0}},
                     zoo_dir=tmp_path)
    weights = entry.weights.read_bytes()
    zoo.set_decision(entry.name, 0.75, {"chosen_on": "train"}, {"IoU_c": 2.0}, tmp_path)
    loaded_config, _ = zoo.load(entry.name, tmp_path)
    assert loaded_config.model.logit_adjustment == 0.75 and loaded_config.model.name == config.model.name
    record = zoo.find(entry.name, tmp_path).provenance
    assert record["decision"] == {"logit_adjustment": 0.75, "chosen_on": "train"}
    assert record["val_scores"] == {"IoU_c": 2.0} and record["command"] == PROVENANCE["command"]
    assert entry.weights.read_bytes() == weights
    with pytest.raises(zoo.ZooError, match="logit_adjustment -1"):
        zoo.set_decision(entry.name, -1, {}, {}, tmp_path)
    assert zoo.load(entry.name, tmp_path)[0].model.logit_adjustment == 0.75  # a refused rule leaves it as it was


def test_an_entry_that_no_longer_fits_fails_loudly(tiny, tmp_path):
    config, model = tiny
    entry = zoo.save(model, config, "static-world", "static world", PROVENANCE, zoo_dir=tmp_path)
    state = torch.load(entry.weights, weights_only=True)
    state.pop(next(iter(state)))  # as if the model had gained a parameter
    torch.save(state, entry.weights)
    with pytest.raises(zoo.ZooError, match="does not fit the current model"):
        zoo.load(entry)
    entry.weights.unlink()
    with pytest.raises(zoo.ZooError, match="weights .* are missing"):
        zoo.list_entries(tmp_path)
    (tmp_path / "static-world_task1.json").write_text("{}")
    with pytest.raises(zoo.ZooError, match="not a cam4docc-zoo provenance record"):
        zoo.list_entries(tmp_path)
    with pytest.raises(zoo.ZooError, match="no zoo entry 'nothing'"):
        zoo.find("nothing", tmp_path / "empty")


def test_every_shipped_entry_loads_strictly_into_the_current_model():
    if not zoo.ZOO_DIR.is_dir():
        pytest.skip("no zoo shipped yet (benchmarks/bench_forecast.py --save-zoo writes it)")
    entries = zoo.list_entries()
    assert entries, f"{zoo.ZOO_DIR} is shipped but holds no zoo entry"
    for entry in entries:
        config, model = zoo.load(entry)
        assert config.task == entry.task
        for key in ("command", "commit", "world", "steps", "minutes", "machine"):
            assert key in entry.provenance, f"{entry.name}: provenance lacks {key!r}"
    assert zoo.zoo_bytes() <= zoo.MAX_ZOO_BYTES
