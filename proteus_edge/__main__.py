import sys

from proteus_edge.cli import main

# guarded: multiprocessing's forkserver and spawn workers import the main module again
if __name__ == "__main__":
    sys.exit(main())
