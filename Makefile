# Convenience aliases for the two README commands.
.PHONY: setup test
setup:
	bash scripts/setup.sh
test:
	bash scripts/test.sh
