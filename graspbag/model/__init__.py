"""The network and everything that makes or runs one: the FCRN, the fused inference engine, the
precision the hardware computes, losses, checkpoints and their provenance, training, the shipped models."""
