"""Training state, checkpointing, device meshes and logging shared by all trainers."""
