"""Specification: LTLf → DFA (MONA) and the product IMDP × DFA."""

from dkl2prism.spec.dfa import DFA, ltlf_to_dfa
from dkl2prism.spec.product import Product, build_product, state_letters

__all__ = ["DFA", "Product", "build_product", "ltlf_to_dfa", "state_letters"]
