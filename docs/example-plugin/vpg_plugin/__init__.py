"""An example outside package for diffrl-bench (docs/guide/plugins.md)."""
