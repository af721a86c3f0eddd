"""flair-rec: Flexible Listwise ActIon Retrieval for recommendation over huge catalogs.

Importing ``flair_rec`` is cheap and never imports torch: the serving path
(``flair_rec.serving``) depends on this.
"""

__version__ = "0.1.0"

from flair_rec.errors import FlairError  # noqa: E402

__all__ = ["FlairError", "__version__"]
