"""``python -m hw.emulator``: serve an emulated rig on a pty (as ``espin emulator``)."""

from hw.emulator.emulator import main

raise SystemExit(main())
