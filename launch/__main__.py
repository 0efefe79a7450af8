import sys

from launch.entry import main

sys.exit(main())
