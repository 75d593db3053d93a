"""The real-hardware backend: one driver per role named in a rig file (``rig.toml``), and a
safety supervisor that owns the spindle and the stop (docs/hardware.md)."""
