"""Shared test set-up: single-threaded torch (the machine has 2 cores shared by everything)."""

import torch

torch.set_num_threads(1)

# PostgreSQL fixtures (pg_server, pg_url, db_url: SQLite and PostgreSQL) for the store's tests
pytest_plugins = ["pg_support"]
