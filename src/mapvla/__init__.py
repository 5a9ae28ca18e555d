"""mapvla: episodic memory for frozen vision-language-action policies."""
