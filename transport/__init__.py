"""Wire messages, key expressions, Zenoh sessions and byte accounting."""
