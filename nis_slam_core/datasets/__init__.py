"""RGB-D dataset readers, each in its published layout."""
