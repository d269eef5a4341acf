"""Shared test setup: one thread (the suite runs on 2 cores) and float64 helpers."""

import torch

torch.set_num_threads(1)
