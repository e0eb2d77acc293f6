"""Code shared by every wbmpc service: messages, key names, configuration, robot model."""
