"""The simulated world: SAPIEN scene and camera, gripper, object sets, layouts, one grasp trial."""
