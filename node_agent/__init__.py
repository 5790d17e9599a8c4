"""Distributor nodes: the tabular learning kernels and the node process."""
