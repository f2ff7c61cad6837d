"""An example outside suite for diffrl-bench (docs/guide/plugins.md, "A new suite")."""
