"""Reference model of the cycle-level engine (plain Python, event-driven)."""
