"""One module per raw dataset (``python -m converters.<name> --root RAW --out shards/``) and the driver."""
