"""gymnasium environments of flair-rec (imported as ``flair_rec.envs``)."""
