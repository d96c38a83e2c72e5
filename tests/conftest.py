"""Test-session settings."""

import torch

# The PostgreSQL fixtures (pg_server, pg_database, pg_url, db_url): tests/postgres.py.
pytest_plugins = ["postgres"]

# As the CLI does (gamps_cli.cli.common.torch_threads): one intra-op thread. The tensors are small
# and a second thread slows every operation down by orders of magnitude on 2-core VMs.
torch.set_num_threads(1)
