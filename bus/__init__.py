"""Everything that crosses Zenoh: key expressions, message schemas, sessions, traces."""
