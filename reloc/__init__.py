"""reloc: real-time camera relocalization (PoseNet) with Rerun recordings."""

import sys

__version__ = "0.1.0"

if sys.argv[:1] == ["-m"]:  # ``python -m reloc.X`` is starting: Ctrl-C before its main runs exits quietly
    from reloc.cli import quiet_interrupts_until_main

    quiet_interrupts_until_main()
