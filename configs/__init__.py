"""Model configurations and pipeline/training settings shipped as TOML (installed as event3r_stream.configs)."""
