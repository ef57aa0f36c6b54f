"""The communication-node process: exchange service, durable store, replication."""

from runtime.lean import keep_openssl_out

keep_openssl_out()
