"""Single-frame PointNet behaviour-cloning policy (``--policy.type=fm_pointnet``)."""
