"""Data for decoder training: the streaming feature-cache loader (docs/architecture.md §2)."""

from cache_schema.shards import ShardReader
from vidihand.data.catalog import Catalog, build_catalog
from vidihand.data.loader import Batch, FeatureBatchReader, FeatureLoader, build_loader
from vidihand.data.sampler import GridBatchSampler
from vidihand.data.targets import GroundTruth

__all__ = [
    "Batch",
    "Catalog",
    "FeatureBatchReader",
    "FeatureLoader",
    "GridBatchSampler",
    "GroundTruth",
    "ShardReader",
    "build_catalog",
    "build_loader",
]
