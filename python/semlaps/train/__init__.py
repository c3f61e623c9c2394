"""Training (torch): multi-view samples with geometry-consistent augmentation, class
weights, and the LPN training loop (single process or torch DDP via `torchrun`)."""
