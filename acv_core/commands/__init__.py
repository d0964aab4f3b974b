"""Small ``acv-stereo`` sub-commands (``infer``, ``info``)."""
