"""The features service: matches each image against the reference view."""
