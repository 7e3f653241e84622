"""ament_python package ``birotor_bringup``: launch files, parameter files and the graph they start (no executables)."""

from glob import glob

from setuptools import setup

PACKAGE = "birotor_bringup"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=[PACKAGE],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py"))),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml"))),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="birotor maintainers",
    maintainer_email="birotor@example.com",
    description="Launch files and parameter files that start the planar bi-rotor graph.",
    license="Apache-2.0",
)
