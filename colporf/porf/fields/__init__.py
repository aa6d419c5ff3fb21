"""Neural fields: the SDF + colour field of the scene, and the pose / intrinsics residual fields."""
