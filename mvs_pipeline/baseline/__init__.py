"""Classical baselines to compare the learned depth against (plane-sweep NCC)."""
