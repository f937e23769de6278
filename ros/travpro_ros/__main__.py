"""`python -m travpro_ros --ros-args -r image:=/cam/image_raw -p model:=...`"""

import sys

from .node import main

sys.exit(main())
