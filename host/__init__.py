"""What the general-purpose cores do around the RTE: ray generation and shading."""
