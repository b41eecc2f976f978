"""Camera presets (``cameras.toml``) for the built-in scenes and the benchmark meshes."""
