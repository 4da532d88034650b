"""drake_grasp: collaborative grasp planning over multiple object representations in Drake.

Implements Brook, Ciocarlie and Hsiao, "Collaborative Grasp Planning with Multiple Object
Representations" (ICRA 2011) as one Drake systems diagram. Pure algorithms over numpy arrays
live in single-purpose modules; thin Drake ``LeafSystem`` adapters wrap them.
"""

__version__ = "0.1.0"
