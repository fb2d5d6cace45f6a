"""Lightning task, command line and YAML recipes of kalmanbench."""

import os

# Large CPU tensors on 2 MB pages (c10's THP_MEM_ALLOC_ENABLE: 2 MB alignment and
# madvise(MADV_HUGEPAGE) from 2 MB up, read once at torch's first allocation, so this must run
# before torch allocates). A whole sequence's outputs are hundreds of MB of fresh memory, and
# on 4 kB pages their first touch, one page fault per 4 kB, cost as much as the filter itself.
# A user's own setting wins; without transparent huge pages in the kernel it changes nothing.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")
