def cmd_correspond(argv):
    raise NotImplementedError
