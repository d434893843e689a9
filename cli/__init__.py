"""prcl command line."""
