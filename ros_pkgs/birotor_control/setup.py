"""ament_python package ``birotor_control``: see its package.xml and ros_pkgs/README.md."""

from setuptools import setup

PACKAGE = "birotor_control"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=[PACKAGE],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="birotor maintainers",
    maintainer_email="birotor@example.com",
    description="Controller node (cascaded PD or PPO policy) and command mux for the planar bi-rotor.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "controller_node = birotor_control.controller_node:main",
            "cmd_mux = birotor_control.cmd_mux:main",
        ],
    },
)
