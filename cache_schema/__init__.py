"""On-disk contracts of every artifact (docs/architecture.md §2)."""
