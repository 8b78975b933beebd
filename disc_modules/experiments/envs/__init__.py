"""Environment factories for TorchRL (Meta-World, LIBERO)."""
