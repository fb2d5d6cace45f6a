"""The recipes' tests run on the smoke dataset the data tests make (one per session)."""

from tests.datamodules.conftest import smoke_clusters, smoke_root  # noqa: F401  (fixtures)
