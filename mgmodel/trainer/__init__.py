"""Training from Zarr shards: the run's config, processes and devices, the loop, its evaluation and curves."""

from mgmodel.trainer.config import TrainConfig
from mgmodel.trainer.curves import write_curves
from mgmodel.trainer.distributed import DistEnv, amp_dtype, pick_device
from mgmodel.trainer.evaluation import evaluate, grasp_score, rotation_check, segment_distance
from mgmodel.trainer.loop import Trainer, TrainingInterrupted, resume_command, train
from mgmodel.trainer.resources import check_memory

__all__ = ["DistEnv", "TrainConfig", "Trainer", "TrainingInterrupted", "amp_dtype", "check_memory", "evaluate",
           "grasp_score", "pick_device", "resume_command", "rotation_check", "segment_distance", "train",
           "write_curves"]
