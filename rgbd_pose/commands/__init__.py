"""The ``rgbd-pose`` subcommands, each as ``add_<command>(sub)`` (its arguments) next to its handler."""
