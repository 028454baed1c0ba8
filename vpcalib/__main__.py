from vpcalib.cli.main import entry

entry()
