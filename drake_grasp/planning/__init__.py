"""Planning: the cluster, database, collaborative and naive grasp planners, grasp quality and the offline grasp database."""
