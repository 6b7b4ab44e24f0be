"""Task catalogue (conditions, splits), dataset loaders to tensors, and dataset tools."""
