"""Where the browser front end is: the copy shipped as package data or the checkout's ``web/``.

``web/`` at the checkout's top level is the source; a wheel (``pip install .``) ships it inside the
package as ``terrainstudio/_web`` (``setup.py`` maps it). An editable install reads the checkout's
``web/`` (edits show on reload), whether or not its finder maps ``terrainstudio._web``.

Example:
    >>> (find_web_dir() / "index.html").is_file()
    True
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["find_web_dir"]

_CHECKOUT_WEB = Path(__file__).resolve().parents[2] / "web"


def find_web_dir() -> Path:
    """The folder holding ``index.html`` (the one page) and the JS / CSS modules.

    Raises:
        FileNotFoundError: neither the package data nor a checkout's ``web/`` holds ``index.html``.
    """
    shipped = Path(str(resources.files("terrainstudio") / "_web"))
    for d in (shipped, _CHECKOUT_WEB):
        if (d / "index.html").is_file():
            return d
    raise FileNotFoundError(f"web front end: no index.html in {str(shipped)!r} (package data) or {str(_CHECKOUT_WEB)!r} (checkout)")
