"""What the stages share about the process they run in: process-level settings (:mod:`.process`), the
threads and memory the machine offers (:mod:`.resources`) and a small LRU cache (:mod:`.lru`)."""
