"""The cell's pipeline: the stages between the service shell (``cell/service``) and the areas."""
