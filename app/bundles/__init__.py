"""Model bundles: the versioned store on disk and loading a bundle into a served model."""
