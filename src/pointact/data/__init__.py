"""Episode store, datasets, per-sample transforms, normalisation statistics, collate, importers."""
