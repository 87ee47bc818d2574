"""The MASt3R two-view network with online-tunable visual prompts."""
