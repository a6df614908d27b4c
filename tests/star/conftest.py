import torch

# One thread: the networks are small and the CI machine is shared; more threads only contend.
torch.set_num_threads(1)
