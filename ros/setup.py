"""ament_python build of travpro_ros (colcon build in a ROS 2 workspace); `pip install ros/` also works."""

from setuptools import setup

package = "travpro_ros"

setup(
    name=package,
    version="0.1.0",
    packages=[package],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package}"]),
        (f"share/{package}", ["package.xml"]),
    ],
    install_requires=["setuptools", "numpy"],
    zip_safe=True,
    description="travpro's ROS 2 node: camera images in, TravPro maps out",
    license="MIT OR Apache-2.0",
    tests_require=["pytest"],
    # `ros2 run travpro_ros travpro` in a workspace
    entry_points={"console_scripts": [f"travpro = {package}.node:main"]},
)
