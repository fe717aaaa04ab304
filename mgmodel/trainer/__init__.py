"""Training from Zarr shards: the run's config, processes and devices, the loop, its evaluation and curves."""

from mgmodel.trainer.config import TrainConfig
from mgmodel.trainer.curves import write_curves
from mgmodel.trainer.distributed import DistEnv, amp_dtype, pick_device
from mgmodel.trainer.evaluation import evaluate, grasp_score, rotation_check, segment_distance
from mgmodel.trainer.loop import Trainer, train

__all__ = ["DistEnv", "TrainConfig", "Trainer", "amp_dtype", "evaluate", "grasp_score", "pick_device",
           "rotation_check", "segment_distance", "train", "write_curves"]
