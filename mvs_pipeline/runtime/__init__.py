"""What the stages share about the process they run in: process-level settings (:mod:`.process`) and a
small LRU cache (:mod:`.lru`)."""
