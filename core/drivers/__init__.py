"""Hardware roles, their lifecycle, and the real and simulated drivers that fill them."""
