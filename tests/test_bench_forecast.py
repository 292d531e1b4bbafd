"""The pieces of the learning benchmark (benchmarks/bench_forecast.py): overrides per method, the
learning-curve steps, the table and the PNG of the curves."""


import pytest


@pytest.fixture(scope="module")
def bench(load_benchmark):
    return load_benchmark("bench_forecast")


def test_overrides_go_to_every_method_or_to_the_named_one(bench):
    keys = ["ocfnet-dagger", "static-world"]
    split = bench.method_overrides(["optim.lr=1e-3", "ocfnet-dagger:model.voxel_factor=4"], keys)
    assert split == {"ocfnet-dagger": ["optim.lr=1e-3", "model.voxel_factor=4"], "static-world": ["optim.lr=1e-3"]}
    assert bench.method_overrides(["data.dataroot=C:/x"], keys)["static-world"] == ["data.dataroot=C:/x"]
    with pytest.raises(SystemExit, match="powerbev3d"):
        bench.method_overrides(["powerbev3d:optim.lr=1"], keys)


def test_curve_steps_are_evenly_spaced_and_end_at_the_budget(bench):
    assert bench.curve_steps(1200, 4) == [300, 600, 900, 1200]
    assert bench.curve_steps(3, 5) == [1, 2, 3]  # fewer steps than points: each step once
    assert bench.curve_steps(7, 1) == [7]


def test_table_and_png_of_the_curves(bench, tmp_path):
    points = [{"steps": 5, "minutes": 0.1, "IoU_c": 10.0, "IoU_f": 8.0, "held_IoU_f": 8.0, "motion_gain": 1.0},
              {"steps": 10, "minutes": 0.2, "IoU_c": None, "IoU_f": 0.0, "held_IoU_f": 0.0, "motion_gain": None}]
    ceiling = {"IoU_c": 43.0, "IoU_f": 42.0, "held_IoU_f": 20.0, "motion_gain": 2.1}
    world = {"seed": 3, "train": 8, "val": 2, "val_scenes": ["scene-0004"]}
    table = bench.format_table({"static world": points}, ceiling, world)
    lines = table.splitlines()
    assert "2 sequences of 1 unseen scenes (seed 3)" in lines[0]
    assert lines[3].split()[-4:] == ["10.00", "8.00", "8.00", "1.00"] and "n/a" in lines[4]
    assert lines[-1].startswith("coarse-oracle (ceiling)") and lines[-1].endswith("2.10")
    bench.plot_curves({"static world": points}, ceiling, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_step_checkpoints_save_at_the_curve_steps_and_time_the_end(bench, tmp_path):
    class Trainer:
        global_step = 0
        saved: list = []

        def save_checkpoint(self, path, weights_only=False):
            self.saved.append(path.name)

    trainer, callback = Trainer(), bench.StepCheckpoints(tmp_path, [2, 4])
    callback.on_train_start(trainer, None)
    for step in range(1, 6):
        trainer.global_step = step
        callback.on_train_batch_end(trainer, None, None, None, 0)
    callback.on_train_end(trainer, None)
    assert trainer.saved == ["step000002.ckpt", "step000004.ckpt"] and set(callback.seconds) == {2, 4}
    assert callback.last[0] == 5 and callback.last[1] >= callback.seconds[4]


def test_step_progress_prints_every_tenth_of_the_run(bench, capsys):
    class Trainer:
        global_step = 0

    trainer, callback = Trainer(), bench.StepProgress("static world", 25)
    callback.on_train_start(trainer, None)
    for step in range(0, 26):  # Lightning's global step after each batch: 1..25 (0 never prints)
        trainer.global_step = step
        callback.on_train_batch_end(trainer, None, None, None, 0)
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(",")[0] for line in lines] == [f"static world: step {s} / 25" for s in range(2, 26, 2)]
    assert all(line.endswith(" min") for line in lines)


def test_the_provenance_command_ships_no_folder_of_this_machine(bench):
    command = bench.portable_command(bench.__file__, [
        "--save-zoo", "--out", "/tmp/x/bf", "--json", "/tmp/x/z.json", "--steps", "5", "data.dataroot=/data/sets/world",
        "ocfnet-dagger:optim.lr=2e-3"])
    assert command == ("python benchmarks/bench_forecast.py --save-zoo --out bf --json z.json --steps 5 "
                       "data.dataroot=world ocfnet-dagger:optim.lr=2e-3")
