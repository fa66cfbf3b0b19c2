"""Expert policies and LeRobotDataset v3 generation for the fm-il tasks."""
