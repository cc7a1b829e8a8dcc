"""The interface contract: topics and fields -> observation and action vectors (live and bags)."""

from csil_ros.contract.schema import (Contract, contract_from_dict, ContractError,
                                      load_contract)
from csil_ros.contract.vectorize import (compile_contract, CompiledContract, LiveObservation,
                                         VectorizeError)

__all__ = ['compile_contract', 'CompiledContract', 'Contract', 'contract_from_dict',
           'ContractError', 'LiveObservation', 'load_contract', 'VectorizeError']
