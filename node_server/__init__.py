"""The communication-node process: exchange service, durable store, replication."""
