"""Multi-step offline pipelines and experiment grids (imported as ``flair_rec.pipelines``)."""
