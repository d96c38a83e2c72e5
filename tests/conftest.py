"""Test-session settings."""

import os

import torch

# The PostgreSQL fixtures (pg_server, pg_database, pg_url, db_url): tests/postgres.py.
pytest_plugins = ["postgres"]

# As the CLI does (gamps_cli.cli.common.torch_threads): one intra-op thread. The tensors are small
# and a second thread slows every operation down by orders of magnitude on 2-core VMs.
torch.set_num_threads(1)


# A guard: os._exit in the pytest process itself would end the session at once with exit
# code 0, the remaining tests never run (gamps's own os._exit belongs to the `gamps`
# process only: gamps_cli.cli.run, not main). Forked children (other pids) exit as usual.
_real_exit, _session_pid = os._exit, os.getpid()


def _guarded_exit(code):
    if os.getpid() == _session_pid:
        raise RuntimeError(f"os._exit({code}) called in the pytest process: it would end the test session")
    _real_exit(code)


os._exit = _guarded_exit
