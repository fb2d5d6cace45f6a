"""Lightning task, command line and YAML recipes of kalmanbench."""
