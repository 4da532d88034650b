"""Objects: the household model database, its shape generators and users' own meshes."""
