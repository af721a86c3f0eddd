"""What several test modules share (no test module imports another): bundles, servers,
the CLI, catalog files and tiny run settings. The fixtures over them are in conftest.py."""
