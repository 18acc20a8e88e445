"""Evaluation: whole sequences through a trained model, the devkit metrics as torchmetrics, tables,
plots, the pair probes and the reference baselines (zero motion, mean velocity, KISS-ICP)."""
