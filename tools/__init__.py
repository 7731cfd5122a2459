"""Developer tools: generators of the committed vectors and other files derived from a single source."""
