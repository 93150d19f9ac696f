"""The loop's controller stage: the vehicle's position and attitude control laws (written once in
``flightstack.model.equations``) turned into the body wrench the allocator is asked for."""
