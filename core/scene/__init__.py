"""The scene: the robot's mesh and cables, the objects and their cameras, every setting, and
the scene-file reader (the inputs of the chain ``p -> X -> I -> l``)."""
