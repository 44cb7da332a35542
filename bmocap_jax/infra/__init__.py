"""Infrastructure below the models: train state, orbax checkpoints, meshes, the step loop, logs."""
