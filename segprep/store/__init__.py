"""The segprep store: one Zarr v3 directory per dataset split, its layout fixed by `schemas/`."""

from segprep.store.store import atomic_store, child_groups, open_store, root_attributes, write_table

__all__ = ["atomic_store", "child_groups", "open_store", "root_attributes", "write_table"]
