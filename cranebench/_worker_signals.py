"""Preloaded by the evaluation's forkserver (`cranebench.workers.WorkerPool`) before it forks
any worker: the workers then ignore SIGINT from their first instant.

Ctrl-C reaches the whole foreground process group; the driver alone handles it and stops the
workers, so no worker prints a traceback of an interrupted import or episode.
"""

import signal

signal.signal(signal.SIGINT, signal.SIG_IGN)
