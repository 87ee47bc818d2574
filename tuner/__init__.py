"""Online prompt tuning: the local-global self-supervised adaptation of the visual prompts."""
