"""Detection: the batched mask service over Zenoh and its pluggable backends."""
