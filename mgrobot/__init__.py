"""MetaGrasp simulation: SAPIEN scene, gripper, object sets, the collector, evaluation and replay."""
