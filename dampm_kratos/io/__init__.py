"""Everything that touches files: terrain and release readers, vector files, particle files, atomic writes."""
