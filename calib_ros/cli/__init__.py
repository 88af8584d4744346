"""The ``calib-ros`` command line: one module per verb (``add_arguments`` + ``run``)."""
