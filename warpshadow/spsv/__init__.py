"""Split-plane shadow volumes (Laine, Graphics Hardware 2005); in progress: the volumes."""
