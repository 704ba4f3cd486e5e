"""Config files: YAML with line numbers, the machine file, job files and G-code programs."""
