"""An example outside package for diffrl-bench (docs/plugins.md)."""
