"""Trained SAC experts for the locomotion tasks: weights (safetensors) and evaluated returns."""
