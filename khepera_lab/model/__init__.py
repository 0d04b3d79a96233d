"""What a run is made of: the Khepera IV model, scenario models and their YAML/JSON documents, the
validation every input goes through, and where the shipped assets live. Imports nothing of the package
above it (no physics, no controllers)."""
