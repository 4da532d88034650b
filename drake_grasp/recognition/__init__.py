"""Recognition: distance fields of the model database and the object recognizer."""
