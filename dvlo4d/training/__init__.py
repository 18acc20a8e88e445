"""Training: the LightningModule (Temporal Clip Training, Collective Average Loss), the losses, the
Trainer with its callbacks (checkpoints, pre-emption, resume checks) and the demo's dashboards."""
