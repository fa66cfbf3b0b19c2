"""Code shared by every fm-il point-cloud policy: config fields, the multi-frame encoder, the BC policy
skeleton and the processor pipeline. Each policy type adds only its action head."""
