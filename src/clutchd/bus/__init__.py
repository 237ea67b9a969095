"""Bus shell: DBC codec, E2E protection, signal mapping, validity and python-can transport."""
