"""One recipe per backbone family, one file each, registered in ``bench.registry.RECIPES``."""
