import sys

from proteus_edge.cli import main

sys.exit(main())
