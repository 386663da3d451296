"""On-disk formats other tools read and write: LIBERO/robomimic HDF5 demos, LeRobot v3 datasets."""
