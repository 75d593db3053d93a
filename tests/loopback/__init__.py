"""Loopback peers that speak the rig's real wire protocols on 127.0.0.1, started by tests."""
