"""``python -m plant_emulators``: the ``plant-emulator`` command."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
