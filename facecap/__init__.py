"""The whole chain: `facecap demo` (synthetic actor end to end), `facecap run config.toml`, `facecap keys`."""
