"""Loop files shipped inside the package, for commands that must work from a wheel.

``apc-gateway demo`` and ``apc-gateway bench gateway`` run the shipped quadruple-tank loop
files; a wheel or site-packages install has no ``configs/`` directory, so the package
carries a copy. ``configs/`` stays the operator-facing set of examples;
``tests/test_packaged_configs.py`` keeps every copy here byte-identical to its original
there.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = ["QUADTANK_MODBUS", "QUADTANK_MODBUS_1REQ", "packaged_loop_file"]

QUADTANK_MODBUS = "quadtank-modbus.toml"
"""The quadruple tank over Modbus TCP (a copy of ``configs/quadtank-modbus.toml``)."""

QUADTANK_MODBUS_1REQ = "quadtank-modbus-1req.toml"
"""The same loop in one function 23 request per cycle (``bench gateway --layout 1req``)."""


def packaged_loop_file(name: str = QUADTANK_MODBUS) -> Path:
    """The path of a loop file shipped in the package.

    Parameters
    ----------
    name : str
        File name, e.g. ``"quadtank-modbus.toml"``.

    Returns
    -------
    pathlib.Path
        The file inside the installed package.

    Raises
    ------
    FileNotFoundError
        When the package has no such file, or is not installed as plain files (a zip
        import): the loop runtime needs a real file.
    """
    resource = files(__name__).joinpath(name)
    if not isinstance(resource, Path) or not resource.is_file():
        raise FileNotFoundError(f"{name}: not a loop file shipped in {__name__} ({resource})")
    return resource
