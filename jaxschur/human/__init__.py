"""Human motion: the canonical 22-joint clip, loaders of real formats, the synthesiser, captions."""
