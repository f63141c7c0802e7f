"""What a servo engineer designs: plants, loop structure, LQG/LTR, filters, optimisation.

Every module here is pure: no I/O, no plotting, no global state. Frequencies are in
hertz at the interface with the sample time passed explicitly; radians only inside
formulas. Equation numbers refer to the seed design report
(``enhanced_rdob_dual_stage_hdd.txt``).
"""
