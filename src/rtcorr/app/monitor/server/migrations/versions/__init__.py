"""The revisions, oldest first: 0001 the first schema."""
