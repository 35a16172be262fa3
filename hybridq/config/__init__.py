"""The config: the structured schema Hydra checks (`schema`) and the parts built from it
(`build`). Imports the choices the lower layers own."""
