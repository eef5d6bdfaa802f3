"""Shared test set-up."""

import torch

# The tests run many tiny tensor operations, for which a second intra-op thread costs more
# than it gives (and oversubscribes a 2-core CI machine).
torch.set_num_threads(1)
