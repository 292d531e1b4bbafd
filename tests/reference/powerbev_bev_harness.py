"""PowerBEV's BEV labels and metrics (github EdwardLeeLPZ/PowerBEV, its HEAD), run from its mirror
(``powerbev_harness``'s importer): nothing of them is copied into this repository.

- ``powerbev_metrics()``: its ``powerbev/metrics.py`` (``IntersectionOverUnion``,
  ``PanopticMetric``), executed from the mirror with its three ``pytorch_lightning.metrics``
  imports (Lightning 1.2, not installable beside ours) served by torchmetrics: ``Metric`` (its
  ``add_state`` / ``update`` / ``compute``; the ``compute_on_step`` argument dropped),
  ``stat_scores_multiple_classes`` by ``multiclass_stat_scores`` (per class tp, fp, tn, fn,
  support) and ``reduce`` by torchmetrics' ``reduce``. Nothing else of the file is changed.
- ``powerbev_instance_labels(nusc, sample_tokens, ...)``: its dataset's label generation for one
  sequence, its own methods (``record_instance``, ``refine_instance_poly``, ``get_label``,
  ``_get_poly_region_in_image``) on a ``FuturePredictionDataset`` made without its ``__init__``
  (which would read the official split and every image), called in the order its
  ``__getitem__`` calls them.
"""

from __future__ import annotations

import ast
import functools
import types

import torch

from reference import powerbev_harness
from reference.model_harness import GitTree, mirrors_root


@functools.lru_cache(maxsize=None)
def powerbev_metrics() -> types.SimpleNamespace:
    """PowerBEV's ``IntersectionOverUnion`` and ``PanopticMetric`` classes (module docstring)."""
    import torchmetrics
    from torchmetrics.functional.classification import multiclass_stat_scores
    from torchmetrics.utilities.distributed import reduce

    tree = GitTree(mirrors_root() / powerbev_harness.POWERBEV / "repo")
    source = tree.read("powerbev/metrics.py")
    module = ast.parse(source)
    module.body = [node for node in module.body if not (
        isinstance(node, ast.ImportFrom) and (node.module or "").startswith("pytorch_lightning"))]

    class Metric(torchmetrics.Metric):
        def __init__(self, compute_on_step: bool = False, **kwargs):
            super().__init__(**kwargs)

    def stat_scores_multiple_classes(pred, target, num_classes):
        scores = multiclass_stat_scores(pred.reshape(-1), target.reshape(-1), num_classes, average=None)
        return tuple(scores[:, k].float() for k in range(5))  # tp, fp, tn, fn, support

    namespace = {"__name__": "powerbev.metrics", "Metric": Metric,
                 "stat_scores_multiple_classes": stat_scores_multiple_classes, "reduce": reduce}
    exec(compile(module, f"mirror:{tree.commit[:12]}:powerbev/metrics.py", "exec"), namespace)
    return types.SimpleNamespace(IntersectionOverUnion=namespace["IntersectionOverUnion"],
                                 PanopticMetric=namespace["PanopticMetric"], commit=tree.commit)


def powerbev_instance_labels(nusc, sample_tokens: list[str], x_bound, y_bound,
                             receptive_field: int = 3) -> tuple[torch.Tensor, dict]:
    """PowerBEV's instance labels ``T x H x W`` (int64) and its instance map (token -> id) of the sequence of key frames
    ``sample_tokens`` (its ``TIME_RECEPTIVE_FIELD`` first ones are the past and present) of the
    devkit's ``nusc``, on the BEV bounds ``x_bound`` / ``y_bound`` (lower, upper, step)."""
    powerbev_harness.load_powerbev()
    import powerbev.data
    from powerbev.utils.geometry import calculate_birds_eye_view_parameters

    cfg = powerbev_harness.powerbev_config({"LIFT": {"X_BOUND": list(x_bound), "Y_BOUND": list(y_bound)},
                                            "TIME_RECEPTIVE_FIELD": receptive_field,
                                            "N_FUTURE_FRAMES": len(sample_tokens) - receptive_field})
    dataset = powerbev.data.FuturePredictionDataset.__new__(powerbev.data.FuturePredictionDataset)
    dataset.nusc, dataset.cfg, dataset.is_lyft = nusc, cfg, False
    dataset.sequence_length = len(sample_tokens)
    resolution, start, dimension = calculate_birds_eye_view_parameters(cfg.LIFT.X_BOUND, cfg.LIFT.Y_BOUND,
                                                                       cfg.LIFT.Z_BOUND)
    dataset.bev_resolution, dataset.bev_start_position, dataset.bev_dimension = (
        resolution.numpy(), start.numpy(), dimension.numpy())
    # its __getitem__, less the images, ego motion and the labels derived from the instances
    instance_map = {}
    dataset.visible_instance_set, dataset.instance_dict, dataset.egopose_list = set(), {}, []
    for counter, token in enumerate(sample_tokens):
        dataset.counter = counter
        instance_map = dataset.record_instance(nusc.get("sample", token), instance_map)
    for token in dataset.instance_dict:
        dataset.instance_dict[token] = dataset.refine_instance_poly(dataset.instance_dict[token])
    dataset.visible_instance_set = set()
    instances = []
    for counter in range(dataset.sequence_length):
        dataset.counter = counter
        instances.append(dataset.get_label()[1][0])
    return torch.stack(instances), instance_map
