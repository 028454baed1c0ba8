import sys

from vpcalib.cli.main import main

sys.exit(main())
