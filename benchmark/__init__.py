"""ACE0 vs COLMAP benchmark: pose accuracy and Nerfacto view synthesis."""
