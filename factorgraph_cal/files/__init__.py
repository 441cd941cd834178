"""The readers and writers of user files: robot.toml, measurement CSVs, CASPR, JSON rows, datasets."""
