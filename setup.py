"""Package layout for setuptools (the metadata is in pyproject.toml).

The browser front end lives at the checkout's top level (``web/``); it ships inside the package as
``terrainstudio/_web`` (package data), so a plain ``pip install .`` serves the app too.
"""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["terrainstudio*"]) + ["terrainstudio._web"],
    package_dir={"terrainstudio._web": "web"},
    package_data={"terrainstudio.robots": ["data/*.yaml"], "terrainstudio._web": ["*.html", "*.js", "*.css", "*.svg"]},
)
