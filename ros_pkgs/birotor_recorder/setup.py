"""ament_python package ``birotor_recorder``: see its package.xml and ros_pkgs/README.md."""

from setuptools import setup

PACKAGE = "birotor_recorder"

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
    description="Recorder node writing a bi-rotor run as one rosbag2-compatible MCAP file.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "recorder = birotor_recorder.recorder:main",
        ],
    },
)
