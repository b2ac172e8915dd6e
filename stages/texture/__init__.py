"""texture: dynamic textures by alpha-expansion (the paper's Eq. 5)."""
