"""The committed test vectors and conformance transcripts (PROTOCOL.md §9); data, read by the tests."""
