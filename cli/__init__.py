"""prcl command line (click): ``prcl optimize | seqconv | eval | demo | devices``."""
