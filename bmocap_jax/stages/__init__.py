"""Stages (layer 6): drivers that compose data, models and interop, and may touch files."""
