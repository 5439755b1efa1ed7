"""Child processes the tests send Ctrl-C to."""

import signal


def with_ctrl_c():
    """``preexec_fn`` for a child that must see SIGINT: a shell that starts the test run in the background
    (``nohup ... &``, some CI runners) hands it down ignored, and Python then leaves it ignored."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
