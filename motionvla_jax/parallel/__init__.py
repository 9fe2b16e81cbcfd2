"""Device meshes and the logical-axis rules that map named array dimensions onto them."""
