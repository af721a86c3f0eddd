"""Serving: model bundles, ``Recommender`` and the HTTP app. Never imports torch."""
