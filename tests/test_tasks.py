import pytest

from cam4docc.engine.config import ExperimentConfig, load_experiment
from cam4docc.tasks import GMO, GMO_ONLY_TASKS, GSO, TASKS, get_task


def test_the_task_table_gives_classes_counts_and_titles():
    assert GMO_ONLY_TASKS == (1, 2)
    assert [TASKS[t].num_classes for t in TASKS] == [2, 2, 3, 3]
    assert TASKS[3].classes == (GMO, GSO) and not TASKS[1].fine and TASKS[2].fine
    assert TASKS[4].heading == "Task 4: fine-grained GMO, fine-grained GSO, free space"
    for bad in (0, 5, True, "1"):
        with pytest.raises(ValueError, match=r"one of \(1, 2, 3, 4\)"):
            get_task(bad)


def test_the_model_predicts_the_tasks_class_count():
    for task in TASKS:
        assert load_experiment("tiny", [f"task={task}"]).model.num_classes == TASKS[task].num_classes
    with pytest.raises(ValueError, match="task"):
        ExperimentConfig(task=5)
