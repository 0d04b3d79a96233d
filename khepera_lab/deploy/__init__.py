"""From the lab to a real Khepera IV: a policy exported as C99 or ONNX, and the simulator bridge that lets
the robot program in ``deploy/khepera4`` drive a pymunk world (software in the loop)."""
